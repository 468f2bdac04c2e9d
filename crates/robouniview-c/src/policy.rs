//! `rv_policy`: load, step (one robot, a robot slot, a batch), reset, queries, free.

use std::cell::RefCell;
use std::ffi::{c_char, CString};
use std::sync::{Mutex, MutexGuard};

use robouniview::policy::{Action, Policy, PolicyOptions};
use robouniview::WeightStorage;
use robouniview::{BackendChoice, GpuOptions};

use crate::convert::{non_null, optional_str, Prepared};
use crate::status::{c_string, guard, rv_status, Failure};
use crate::types::*;

/// A loaded policy (opaque). Made by `rv_policy_load`, released by `rv_policy_free`.
///
/// Internally locked: calls on one policy from several threads are safe and serialize (a step
/// waits while another thread's step on the same policy runs). `rv_policy_get_info` and
/// `rv_policy_load_warning` never wait. Different policies are independent.
pub struct rv_policy {
    state: Mutex<State>,
    /// Per robot slot: the warnings of its last successful step.
    warnings: Mutex<Vec<Vec<CString>>>,
    info: Info,
}

/// What a step changes, under the lock.
struct State {
    policy: Policy,
    /// Copy buffers for images whose rows are not contiguous, reused from step to step.
    scratch: [Vec<u8>; 2],
}

/// What the policy tells about itself, fixed at load.
struct Info {
    adapter: CString,
    adapter_name: CString,
    backend: CString,
    device_type: CString,
    driver: CString,
    kernels: CString,
    config_json: CString,
    load_warnings: Vec<CString>,
    max_robots: usize,
    max_batch: usize,
    weights_f16: bool,
    load_ms: f64,
}

// Handles are shared between threads (the policy is internally locked): everything in one must
// be Send and Sync, or the promise in the header would be a lie.
const _: () = {
    const fn send_sync<T: Send + Sync>() {}
    send_sync::<rv_policy>();
};

impl rv_policy {
    fn lock(&self) -> Result<MutexGuard<'_, State>, Failure> {
        self.state.lock().map_err(|_| {
            Failure::internal(
                "policy: an earlier call on this policy panicked inside the library and may have left it half-updated; free it and \
                 load it again",
            )
        })
    }

    /// Keep `robot`'s warnings (an empty list allocates nothing); returns their count.
    fn keep_warnings(&self, robot: usize, warnings: Vec<String>) -> usize {
        let n = warnings.len();
        let mut all = self.warnings.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(slot) = all.get_mut(robot) {
            if n > 0 || !slot.is_empty() {
                *slot = warnings.into_iter().map(c_string).collect();
            }
        }
        n
    }

    fn check_robot(&self, robot: usize, what: &str) -> Result<(), Failure> {
        let n = self.info.max_robots;
        if robot >= n {
            return Err(Failure::invalid(what, format!("id {robot} is not one of the {n} robot slots chosen at load (0..{n})")));
        }
        Ok(())
    }
}

/// The policy behind a handle, or an error naming `policy`.
///
/// # Safety
/// `p` is NULL or a handle from `rv_policy_load` not yet freed.
unsafe fn handle<'a>(p: *const rv_policy) -> Result<&'a rv_policy, Failure> {
    // SAFETY: the caller's promise.
    unsafe { p.as_ref() }.ok_or_else(|| Failure::invalid("policy", "is NULL (did rv_policy_load fail?)"))
}

/// `out` for writing, or an error naming it.
///
/// # Safety
/// `out` is NULL or valid for writing a `T`.
unsafe fn out_ref<'a, T>(out: *mut T, what: &str) -> Result<&'a mut T, Failure> {
    // SAFETY: the caller's promise.
    unsafe { out.as_mut() }.ok_or_else(|| Failure::null(what))
}

fn to_c_action(a: &Action, warning_count: usize) -> rv_action {
    rv_action { arm: a.arm, gripper: a.gripper, gripper_prob: a.gripper_prob, latency_ms: a.latency_ms, warning_count }
}

fn backend(value: rv_backend) -> Result<BackendChoice, Failure> {
    Ok(match value {
        RV_BACKEND_AUTO => BackendChoice::Auto,
        RV_BACKEND_VULKAN => BackendChoice::Vulkan,
        RV_BACKEND_GL => BackendChoice::Gl,
        RV_BACKEND_METAL => BackendChoice::Metal,
        RV_BACKEND_DX12 => BackendChoice::Dx12,
        other => {
            return Err(Failure::invalid(
                "options.backend",
                format!("{other} is not a backend (RV_BACKEND_AUTO 0, _VULKAN 1, _GL 2, _METAL 3, _DX12 4)"),
            ))
        }
    })
}

/// Options with every default: the embedded tokenizer, any backend, the best adapter, f32
/// weights, one robot, no batching. Set `weights` before loading.
#[no_mangle]
pub extern "C" fn rv_load_options_default() -> rv_load_options {
    rv_load_options {
        weights: std::ptr::null(),
        tokenizer: std::ptr::null(),
        backend: RV_BACKEND_AUTO,
        adapter: std::ptr::null(),
        weights_f16: false,
        max_robots: 1,
        max_batch: 1,
    }
}

/// Load a policy: weights (with their configuration), tokenizer, device, pipelines and every
/// step's dispatch plan. Slow (seconds: the kernels compile here), never in a control loop.
///
/// On success `*out` is the new policy; on failure `*out` is NULL and the status says why
/// (`RV_FILE`, `RV_FORMAT`, `RV_NO_DEVICE`, `RV_INVALID_ARGUMENT` for an option, ...).
///
/// # Safety
/// `options` is NULL or points to an `rv_load_options` whose strings are NULL or
/// NUL-terminated; `out` is NULL or valid for writing a pointer.
#[no_mangle]
pub unsafe extern "C" fn rv_policy_load(options: *const rv_load_options, out: *mut *mut rv_policy) -> rv_status {
    guard("rv_policy_load", || {
        // SAFETY: the caller's promise (each function below documents its own).
        let out = unsafe { out_ref(out, "out")? };
        *out = std::ptr::null_mut();
        let o = unsafe { non_null(options, "options")? };
        let weights = unsafe { optional_str(o.weights, "options.weights")? }.ok_or_else(|| Failure::null("options.weights"))?;
        let tokenizer = unsafe { optional_str(o.tokenizer, "options.tokenizer")? };
        // The runtime reports a tokenizer file it cannot open as malformed: say RV_FILE.
        if let Some(path) = tokenizer {
            if let Err(e) = std::fs::File::open(path) {
                return Err(Failure { status: rv_status::RV_FILE, message: format!("options.tokenizer: {path}: {e}") });
            }
        }
        let adapter = unsafe { optional_str(o.adapter, "options.adapter")? };
        for (what, n) in [("options.max_robots", o.max_robots), ("options.max_batch", o.max_batch)] {
            if n > RV_MAX_ROBOTS {
                return Err(Failure::invalid(what, format!("is {n}, at most RV_MAX_ROBOTS = {RV_MAX_ROBOTS}")));
            }
        }
        let options = PolicyOptions {
            gpu: GpuOptions { backend: backend(o.backend)?, adapter_filter: adapter.map(str::to_string), ..GpuOptions::default() },
            weight_storage: if o.weights_f16 { WeightStorage::F16 } else { WeightStorage::F32 },
            max_robots: o.max_robots,
            max_batch: o.max_batch,
            ..PolicyOptions::default()
        };
        let policy = Policy::load(weights, tokenizer, &options)?;
        let ctx = policy.gpu();
        let info = Info {
            adapter: c_string(policy.adapter_info()),
            adapter_name: c_string(ctx.info.name.clone()),
            backend: c_string(format!("{:?}", ctx.info.backend)),
            device_type: c_string(format!("{:?}", ctx.info.device_type)),
            driver: c_string(format!("{} {}", ctx.info.driver, ctx.info.driver_info).trim().to_string()),
            kernels: c_string(ctx.tier.name()),
            config_json: c_string(policy.config().to_json()),
            load_warnings: policy.load_warnings().iter().cloned().map(c_string).collect(),
            max_robots: policy.max_robots(),
            max_batch: policy.max_batch(),
            weights_f16: o.weights_f16,
            load_ms: policy.load_ms(),
        };
        let warnings = Mutex::new(vec![Vec::new(); info.max_robots]);
        let handle = Box::new(rv_policy { state: Mutex::new(State { policy, scratch: [Vec::new(), Vec::new()] }), warnings, info });
        *out = Box::into_raw(handle);
        Ok(())
    })
}

/// Release a policy and everything it holds (GPU buffers, device). NULL is ignored. The policy
/// must not be in use by another thread, and must not be used or freed again afterwards.
///
/// # Safety
/// `policy` is NULL or a handle from `rv_policy_load` not yet freed, used by no other thread.
#[no_mangle]
pub unsafe extern "C" fn rv_policy_free(policy: *mut rv_policy) {
    if policy.is_null() {
        return;
    }
    crate::status::guard_value("rv_policy_free", (), || {
        // SAFETY: the caller's promise: a live handle made by `Box::into_raw` in `rv_policy_load`.
        drop(unsafe { Box::from_raw(policy) });
    });
}

/// One control step of robot 0 (`rv_policy_step_robot` with robot 0).
///
/// # Safety
/// As `rv_policy_step_robot`.
#[no_mangle]
pub unsafe extern "C" fn rv_policy_step(policy: *mut rv_policy, observation: *const rv_observation, action: *mut rv_action) -> rv_status {
    // SAFETY: the same contract.
    unsafe { step_robot("rv_policy_step", policy, 0, observation, action) }
}

/// One control step of `robot` (0..max_robots): reads and extends that robot's history only.
/// Every input is checked before anything is written (pointers, sizes and strides, the
/// calibrations and the image sizes against them and the model's cameras, the robot state, the
/// instruction); a step that fails leaves the history as it was and sets `*action` to zeros.
/// The action's `warning_count` warnings are read with `rv_policy_warning`.
///
/// # Safety
/// `policy` is NULL or a live handle; `observation` is NULL or points to an observation whose
/// non-NULL pointers point to memory of the sizes its fields describe; `action` is NULL or
/// valid for writing an `rv_action`.
#[no_mangle]
pub unsafe extern "C" fn rv_policy_step_robot(
    policy: *mut rv_policy,
    robot: usize,
    observation: *const rv_observation,
    action: *mut rv_action,
) -> rv_status {
    // SAFETY: the same contract.
    unsafe { step_robot("rv_policy_step_robot", policy, robot, observation, action) }
}

/// # Safety
/// As `rv_policy_step_robot`.
unsafe fn step_robot(
    function: &str,
    policy: *mut rv_policy,
    robot: usize,
    observation: *const rv_observation,
    action: *mut rv_action,
) -> rv_status {
    guard(function, || {
        // SAFETY: the caller's promise (each function documents its own).
        let out = unsafe { out_ref(action, "action")? };
        *out = rv_action::default();
        let p = unsafe { handle(policy)? };
        let obs = unsafe { non_null(observation, "observation")? };
        p.check_robot(robot, "robot")?;
        let mut state = p.lock()?;
        let State { policy, scratch } = &mut *state;
        let prepared = unsafe { Prepared::new(obs, "observation", scratch)? };
        let result = policy.step_robot(robot, &prepared.observation()?);
        prepared.into_scratch(scratch);
        drop(state);
        let mut a = result?;
        let n = p.keep_warnings(robot, std::mem::take(&mut a.warnings));
        *out = to_c_action(&a, n);
        Ok(())
    })
}

thread_local! {
    /// Per entry of this thread's last `rv_policy_step_batch`: its failure message, or "".
    static BATCH_ERRORS: RefCell<Vec<CString>> = const { RefCell::new(Vec::new()) };
    /// The warning `rv_policy_warning` last returned on this thread.
    static WARNING: RefCell<CString> = RefCell::new(CString::default());
}

/// Several robots' steps, in the order given: `actions[i]` and `statuses[i]` are entry `i`'s.
/// One robot's bad input (or an id that is not a slot) fails that entry only (its action is
/// zeros, its history unchanged); the others step. On a policy loaded with `max_batch` > 1 up
/// to that many distinct robots run as one GPU submission (each robot's action agrees with its
/// step alone to about 1e-5 relative, gripper decisions identical); with `max_batch` 1 they run
/// one after another, bit-identical to `rv_policy_step_robot`. A robot listed twice steps twice.
///
/// Returns `RV_OK` when every entry stepped; otherwise the status of the first entry that
/// failed, with `rv_last_error_message()` listing every failed entry and
/// `rv_batch_error_message(i)` entry `i`'s message. When the call itself fails (a NULL policy
/// or array, an overflowing `count`, a policy that panicked earlier) it returns that status and
/// writes neither `actions` nor `statuses`. `count` 0 does nothing (`entries`, `actions` and
/// `statuses` may then be NULL).
///
/// # Safety
/// `policy` is NULL or a live handle; `entries`, `actions` and `statuses` are NULL or point to
/// `count` elements (entries as for `rv_policy_step_robot`'s observation).
#[no_mangle]
pub unsafe extern "C" fn rv_policy_step_batch(
    policy: *mut rv_policy,
    entries: *const rv_batch_entry,
    count: usize,
    actions: *mut rv_action,
    statuses: *mut rv_status,
) -> rv_status {
    let _ = BATCH_ERRORS.try_with(|b| b.borrow_mut().clear());
    guard("rv_policy_step_batch", || {
        // SAFETY: the caller's promise (each function documents its own).
        let p = unsafe { handle(policy)? };
        if count == 0 {
            return Ok(());
        }
        if count > isize::MAX as usize / std::mem::size_of::<rv_batch_entry>() {
            return Err(Failure::invalid("count", format!("{count} entries overflow the address space")));
        }
        for (ptr, what) in [(entries.cast::<u8>(), "entries"), (actions.cast(), "actions"), (statuses.cast(), "statuses")] {
            if ptr.is_null() {
                return Err(Failure::invalid(what, format!("is NULL with count {count}")));
            }
        }
        let mut state = p.lock()?;
        // SAFETY: non-NULL, `count` elements by the caller's promise.
        let entries = unsafe { std::slice::from_raw_parts(entries, count) };
        let actions = unsafe { std::slice::from_raw_parts_mut(actions, count) };
        let statuses = unsafe { std::slice::from_raw_parts_mut(statuses, count) };
        actions.fill(rv_action::default());
        statuses.fill(rv_status::RV_INTERNAL);
        let mut failures: Vec<Option<Failure>> = (0..count).map(|_| None).collect();
        // Check and convert every entry; those that fail are not stepped.
        let mut prepared = Vec::with_capacity(count);
        for (i, e) in entries.iter().enumerate() {
            let what = format!("entries[{i}].observation");
            let mut scratch = [Vec::new(), Vec::new()];
            let checked = p.check_robot(e.robot, &format!("entries[{i}].robot"));
            // SAFETY: the caller's promise for each entry.
            match checked.and_then(|()| unsafe { Prepared::new(&e.observation, &what, &mut scratch) }) {
                Ok(prep) => prepared.push((i, e.robot, prep)),
                Err(f) => failures[i] = Some(f),
            }
        }
        let observations: Vec<_> = prepared.iter().map(|(i, robot, prep)| (*i, *robot, prep.observation())).collect();
        let mut batch = Vec::with_capacity(observations.len());
        let mut index = Vec::with_capacity(observations.len());
        for (i, robot, obs) in observations {
            match obs {
                Ok(obs) => {
                    batch.push((robot, obs));
                    index.push(i);
                }
                Err(f) => failures[i] = Some(f),
            }
        }
        let results = state.policy.step_batch(&batch);
        drop(state);
        for ((i, (robot, _)), result) in index.iter().zip(&batch).zip(results) {
            match result {
                Ok(mut a) => {
                    let n = p.keep_warnings(*robot, std::mem::take(&mut a.warnings));
                    actions[*i] = to_c_action(&a, n);
                }
                Err(e) => failures[*i] = Some(Failure::from(e)),
            }
        }
        let mut first: Option<rv_status> = None;
        let mut listed = Vec::new();
        let mut messages = Vec::with_capacity(count);
        for (i, f) in failures.into_iter().enumerate() {
            match f {
                None => {
                    statuses[i] = rv_status::RV_OK;
                    messages.push(CString::default());
                }
                Some(f) => {
                    statuses[i] = f.status;
                    first.get_or_insert(f.status);
                    listed.push(format!("entry {i} (robot {}): {}", entries[i].robot, f.message));
                    messages.push(c_string(f.message));
                }
            }
        }
        let _ = BATCH_ERRORS.try_with(|b| *b.borrow_mut() = messages);
        match first {
            None => Ok(()),
            Some(status) => Err(Failure {
                status,
                message: format!("rv_policy_step_batch: {} of {count} entries failed: {}", listed.len(), listed.join("; ")),
            }),
        }
    })
}

/// The message of entry `index` of this thread's last `rv_policy_step_batch` call: "" for an
/// entry that stepped, or an index out of range. Valid until this thread's next
/// `rv_policy_step_batch`.
#[no_mangle]
pub extern "C" fn rv_batch_error_message(index: usize) -> *const c_char {
    crate::status::guard_value("rv_batch_error_message", c"".as_ptr(), || {
        BATCH_ERRORS.try_with(|b| b.borrow().get(index).map(|m| m.as_ptr())).ok().flatten().unwrap_or(c"".as_ptr())
    })
}

/// Start a new subtask of robot 0: clears its LSTM history.
///
/// # Safety
/// `policy` is NULL or a live handle.
#[no_mangle]
pub unsafe extern "C" fn rv_policy_reset(policy: *mut rv_policy) -> rv_status {
    guard("rv_policy_reset", || {
        // SAFETY: the caller's promise.
        let p = unsafe { handle(policy)? };
        p.lock()?.policy.reset();
        Ok(())
    })
}

/// Start a new subtask of `robot` (0..max_robots): clears its LSTM history only.
///
/// # Safety
/// `policy` is NULL or a live handle.
#[no_mangle]
pub unsafe extern "C" fn rv_policy_reset_robot(policy: *mut rv_policy, robot: usize) -> rv_status {
    guard("rv_policy_reset_robot", || {
        // SAFETY: the caller's promise.
        let p = unsafe { handle(policy)? };
        p.check_robot(robot, "robot")?;
        p.lock()?.policy.reset_robot(robot)?;
        Ok(())
    })
}

/// `*steps` = robot `robot`'s steps since its last reset (0..max_robots).
///
/// # Safety
/// `policy` is NULL or a live handle; `steps` is NULL or valid for writing a `size_t`.
#[no_mangle]
pub unsafe extern "C" fn rv_policy_robot_steps(policy: *const rv_policy, robot: usize, steps: *mut usize) -> rv_status {
    guard("rv_policy_robot_steps", || {
        // SAFETY: the caller's promise.
        let out = unsafe { out_ref(steps, "steps")? };
        *out = 0;
        let p = unsafe { handle(policy)? };
        p.check_robot(robot, "robot")?;
        *out = p.lock()?.policy.robot_steps(robot);
        Ok(())
    })
}

/// Warning `index` (0..`warning_count`) of robot `robot`'s last successful step, as
/// `*warning`: NUL-terminated UTF-8, valid until this thread's next `rv_policy_warning` call
/// (a copy: other threads stepping the policy do not change it).
///
/// # Safety
/// `policy` is NULL or a live handle; `warning` is NULL or valid for writing a pointer.
#[no_mangle]
pub unsafe extern "C" fn rv_policy_warning(policy: *const rv_policy, robot: usize, index: usize, warning: *mut *const c_char) -> rv_status {
    guard("rv_policy_warning", || {
        // SAFETY: the caller's promise.
        let out = unsafe { out_ref(warning, "warning")? };
        *out = std::ptr::null();
        let p = unsafe { handle(policy)? };
        p.check_robot(robot, "robot")?;
        let all = p.warnings.lock().unwrap_or_else(|e| e.into_inner());
        let list = &all[robot];
        let text = list.get(index).cloned().ok_or_else(|| {
            Failure::invalid("index", format!("{index} is not one of the {} warnings of robot {robot}'s last step", list.len()))
        })?;
        drop(all);
        *out = WARNING
            .try_with(|w| {
                let mut w = w.borrow_mut();
                *w = text;
                w.as_ptr()
            })
            .map_err(|_| Failure::internal("rv_policy_warning: called while this thread exits"))?;
        Ok(())
    })
}

/// `*info` = what the policy tells about itself (adapter, kernels, configuration, robot slots,
/// load time); its strings live as long as the policy. Never waits for a running step.
///
/// # Safety
/// `policy` is NULL or a live handle; `info` is NULL or valid for writing an `rv_policy_info`.
#[no_mangle]
pub unsafe extern "C" fn rv_policy_get_info(policy: *const rv_policy, info: *mut rv_policy_info) -> rv_status {
    guard("rv_policy_get_info", || {
        // SAFETY: the caller's promise.
        let out = unsafe { out_ref(info, "info")? };
        let p = unsafe { handle(policy)? };
        let i = &p.info;
        *out = rv_policy_info {
            adapter: i.adapter.as_ptr(),
            adapter_name: i.adapter_name.as_ptr(),
            backend: i.backend.as_ptr(),
            device_type: i.device_type.as_ptr(),
            driver: i.driver.as_ptr(),
            kernels: i.kernels.as_ptr(),
            config_json: i.config_json.as_ptr(),
            max_robots: i.max_robots,
            max_batch: i.max_batch,
            weights_f16: i.weights_f16,
            load_ms: i.load_ms,
            load_warning_count: i.load_warnings.len(),
        };
        Ok(())
    })
}

/// Load warning `index` (0..`load_warning_count`) as `*warning`, valid as long as the policy.
///
/// # Safety
/// `policy` is NULL or a live handle; `warning` is NULL or valid for writing a pointer.
#[no_mangle]
pub unsafe extern "C" fn rv_policy_load_warning(policy: *const rv_policy, index: usize, warning: *mut *const c_char) -> rv_status {
    guard("rv_policy_load_warning", || {
        // SAFETY: the caller's promise.
        let out = unsafe { out_ref(warning, "warning")? };
        *out = std::ptr::null();
        let p = unsafe { handle(policy)? };
        let list = &p.info.load_warnings;
        let w =
            list.get(index).ok_or_else(|| Failure::invalid("index", format!("{index} is not one of the {} load warnings", list.len())))?;
        *out = w.as_ptr();
        Ok(())
    })
}
