//! `robouniview.Policy` and `robouniview.Action`: `Policy::load` once, `step` every control step
//! (the GIL released while it runs), `reset` at the start of each subtask. A policy loaded with
//! `max_robots` serves several robots: `step_robot`, `reset_robot`, `robot_steps` and
//! `step_batch` (one result per entry, an exception instance for a robot whose step failed).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, MutexGuard};

use numpy::PyArray1;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};
use robouniview::camera::Camera;
use robouniview::policy::{Action, Observation, Policy, PolicyOptions, RobotId};
use robouniview::preprocess::RgbImage;
use robouniview::WeightStorage;
use robouniview::{BackendChoice, GpuOptions};

use crate::camera::PyCamera;
use crate::convert::{self, Pixels};
use crate::errors::{bad_input, bad_type, to_py};

/// What a loaded policy tells about itself; read once at load, so reading it never waits for a
/// step that is running in another thread.
struct PolicyInfo {
    adapter: Vec<(&'static str, String)>,
    config_json: String,
    load_ms: f64,
    load_warnings: Vec<String>,
}

impl PolicyInfo {
    fn of(p: &Policy) -> Self {
        let ctx = p.gpu();
        let info = &ctx.info;
        Self {
            adapter: vec![
                ("name", info.name.clone()),
                ("backend", format!("{:?}", info.backend)),
                ("device_type", format!("{:?}", info.device_type)),
                ("driver", info.driver.clone()),
                ("driver_info", info.driver_info.clone()),
                ("kernels", format!("{:?}", ctx.kind).to_lowercase()),
                ("description", p.adapter_info()),
            ],
            config_json: p.config().to_json(),
            load_ms: p.load_ms(),
            load_warnings: p.load_warnings().to_vec(),
        }
    }

    /// Tests only: destroy the device, as a driver reset would, so the next step fails with
    /// `Error::DeviceLost`.
    fn lose_device(p: &Policy) {
        p.lose_device_for_tests();
    }
}

/// The RoboUniView policy on a GPU (or the software adapter), loaded from a `.safetensors` weight
/// file with its configuration in the metadata.
///
/// Policy(weights, tokenizer=None, backend="auto", adapter=None, weights_f16=False, max_robots=1, max_batch=1, own_device=False)
///
/// - weights: path of the weight file.
/// - tokenizer: path of a `tokenizer.json`; None takes the one embedded in the weight file.
/// - backend: "auto" (a discrete GPU, then an integrated one, then the software adapter),
///   "vulkan", "gl", "metal" or "dx12".
/// - adapter: a case-insensitive substring of the adapter name, or None for the best one.
/// - weights_f16: store the matmul weights as float16 on the GPU (half the memory; floats then
///   agree with the float32 weights to 5e-2 relative instead of 1e-4).
/// - max_robots: robot slots (ids 0..max_robots), each with its own LSTM history (at most 1024).
/// - max_batch: robots one `step_batch` submission runs together (at least 1, at most
///   max_robots: a larger value is clamped; buffers for it are sized at load).
/// - own_device: a device of its own instead of the one that policies of this process loaded
///   with the same backend and adapter share (with their compiled kernels).
///
/// Raises FileNotFoundError for a missing file, ValueError for a malformed weight file or
/// tokenizer (the message names the tensor or field), DeviceError when no adapter matches.
#[pyclass(name = "Policy", module = "robouniview", frozen)]
pub struct PyPolicy {
    policy: Mutex<Policy>,
    steps_since_reset: AtomicUsize,
    info: PolicyInfo,
    weights: String,
    weights_f16: bool,
    max_robots: usize,
    max_batch: usize,
}

fn path_str(what: &str, p: &Path) -> PyResult<String> {
    p.to_str().map(str::to_string).ok_or_else(|| bad_input(what, format!("path {} is not valid UTF-8", p.display())))
}

impl PyPolicy {
    fn lock(&self) -> MutexGuard<'_, Policy> {
        // A panic inside a step would poison the lock; the policy stays usable (a failed step
        // never advances the history), so take it back rather than failing every later call.
        self.policy.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// `steps_since_reset` is robot 0's count, kept outside the lock so reading it never waits.
    fn sync_steps(&self, p: &Policy) {
        self.steps_since_reset.store(p.robot_steps(0), Ordering::Relaxed);
    }

    /// One robot's step on inputs converted under the GIL; the GIL is released while it runs.
    fn step_converted(&self, py: Python<'_>, request: &Request<'_>) -> PyResult<PyAction> {
        let plain = request.plain();
        py.detach(|| {
            let observation = plain.observation()?;
            let mut p = self.lock();
            let action = p.step_robot(plain.robot, &observation);
            self.sync_steps(&p);
            action
        })
        .map(PyAction::from)
        .map_err(to_py)
    }
}

/// A robot id from Python: an int, 0..max_robots (the runtime names an id that is not a slot).
fn robot_id(what: &str, obj: &Bound<'_, PyAny>) -> PyResult<RobotId> {
    let id: i64 = obj.extract().map_err(|_| bad_type(what, "expected an int robot id"))?;
    RobotId::try_from(id).map_err(|_| bad_input(what, format!("id {id} is negative; robot ids are 0..max_robots")))
}

/// One step's inputs, converted from Python under the GIL (images borrowed when C-contiguous).
struct Request<'py> {
    robot: RobotId,
    rgb_static: (usize, usize, Pixels<'py>),
    rgb_gripper: (usize, usize, Pixels<'py>),
    calib_static: Bound<'py, PyCamera>,
    calib_gripper: Bound<'py, PyCamera>,
    robot_obs: Vec<f32>,
    instruction: String,
}

impl<'py> Request<'py> {
    #[allow(clippy::too_many_arguments)]
    fn convert(
        robot: RobotId,
        rgb_static: &Bound<'py, PyAny>,
        rgb_gripper: &Bound<'py, PyAny>,
        calib_static: &Bound<'py, PyAny>,
        calib_gripper: &Bound<'py, PyAny>,
        robot_obs: &Bound<'py, PyAny>,
        instruction: &Bound<'py, PyAny>,
    ) -> PyResult<Self> {
        let camera = |what: &str, obj: &Bound<'py, PyAny>| {
            obj.cast::<PyCamera>().cloned().map_err(|_| bad_type(what, "expected a robouniview.Camera"))
        };
        Ok(Self {
            robot,
            rgb_static: convert::image("static camera image", rgb_static)?,
            rgb_gripper: convert::image("gripper camera image", rgb_gripper)?,
            calib_static: camera("calib_static", calib_static)?,
            calib_gripper: camera("calib_gripper", calib_gripper)?,
            robot_obs: convert::robot_obs("robot state", robot_obs)?,
            instruction: convert::instruction("instruction", instruction)?,
        })
    }

    /// A `step_batch` entry: a 7-tuple (robot, rgb_static, rgb_gripper, calib_static,
    /// calib_gripper, robot_obs, instruction) or a dict with those keys.
    fn from_entry(index: usize, entry: &Bound<'py, PyAny>) -> PyResult<Self> {
        const KEYS: [&str; 7] = ["robot", "rgb_static", "rgb_gripper", "calib_static", "calib_gripper", "robot_obs", "instruction"];
        let what = format!("step_batch entry {index}");
        let fields: Vec<Bound<'py, PyAny>> = if let Ok(d) = entry.cast::<PyDict>() {
            let mut fields = Vec::with_capacity(KEYS.len());
            for key in KEYS {
                fields.push(d.get_item(key)?.ok_or_else(|| bad_input(&what, format!("missing key {key:?}")))?);
            }
            if let Some(extra) = d.keys().iter().find(|k| k.extract::<String>().map_or(true, |k| !KEYS.contains(&k.as_str()))) {
                return Err(bad_input(&what, format!("unknown key {extra}; expected {}", KEYS.join(", "))));
            }
            fields
        } else if let Ok(t) = entry.cast::<PyTuple>() {
            if t.len() != KEYS.len() {
                return Err(bad_input(&what, format!("a tuple of {} values, expected 7 ({})", t.len(), KEYS.join(", "))));
            }
            t.iter().collect()
        } else {
            return Err(bad_type(
                &what,
                "expected a tuple (robot, rgb_static, rgb_gripper, calib_static, calib_gripper, robot_obs, instruction) or a dict",
            ));
        };
        let [robot, rs, rg, cs, cg, obs, instruction] = fields.as_slice() else {
            return Err(bad_input(&what, "expected 7 values"));
        };
        Self::convert(robot_id("robot", robot)?, rs, rg, cs, cg, obs, instruction)
    }

    fn plain(&self) -> PlainRequest<'_> {
        PlainRequest {
            robot: self.robot,
            rgb_static: (self.rgb_static.0, self.rgb_static.1, self.rgb_static.2.bytes()),
            rgb_gripper: (self.rgb_gripper.0, self.rgb_gripper.1, self.rgb_gripper.2.bytes()),
            calib_static: &self.calib_static.get().inner,
            calib_gripper: &self.calib_gripper.get().inner,
            robot_obs: &self.robot_obs,
            instruction: &self.instruction,
        }
    }
}

/// A `Request` as plain references, read while the GIL is released.
struct PlainRequest<'a> {
    robot: RobotId,
    rgb_static: (usize, usize, &'a [u8]),
    rgb_gripper: (usize, usize, &'a [u8]),
    calib_static: &'a Camera,
    calib_gripper: &'a Camera,
    robot_obs: &'a [f32],
    instruction: &'a str,
}

impl<'a> PlainRequest<'a> {
    fn observation(&self) -> Result<Observation<'a>, robouniview::Error> {
        let ((ws, hs, sb), (wg, hg, gb)) = (self.rgb_static, self.rgb_gripper);
        Ok(Observation {
            rgb_static: RgbImage::new("static camera image", ws, hs, sb)?,
            rgb_gripper: RgbImage::new("gripper camera image", wg, hg, gb)?,
            calib_static: self.calib_static,
            calib_gripper: self.calib_gripper,
            robot_obs: self.robot_obs,
            instruction: self.instruction,
        })
    }
}

#[pymethods]
impl PyPolicy {
    #[new]
    #[pyo3(signature = (weights, tokenizer = None, backend = "auto".to_string(), adapter = None, weights_f16 = false, max_robots = 1, max_batch = 1, own_device = false))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        weights: PathBuf,
        tokenizer: Option<PathBuf>,
        backend: String,
        adapter: Option<String>,
        weights_f16: bool,
        max_robots: usize,
        max_batch: usize,
        own_device: bool,
    ) -> PyResult<Self> {
        let weights = path_str("weights", &weights)?;
        let tokenizer = tokenizer.map(|t| path_str("tokenizer", &t)).transpose()?;
        if let Some(t) = &tokenizer {
            // The runtime reports an unreadable tokenizer as malformed; a missing file is
            // FileNotFoundError here, as a missing weight file is.
            std::fs::metadata(t).map_err(|source| to_py(robouniview::Error::Io { path: t.clone(), source }))?;
        }
        let backend: BackendChoice = backend.parse().map_err(to_py)?;
        let options = PolicyOptions {
            gpu: GpuOptions { backend, adapter_filter: adapter, own_device, ..Default::default() },
            weight_storage: if weights_f16 { WeightStorage::F16 } else { WeightStorage::F32 },
            max_robots,
            max_batch,
            ..Default::default()
        };
        // Loading compiles pipelines and uploads the weights: other Python threads keep running.
        let policy = py.detach(|| Policy::load(&weights, tokenizer.as_deref(), &options)).map_err(to_py)?;
        let info = PolicyInfo::of(&policy);
        let (max_robots, max_batch) = (policy.max_robots(), policy.max_batch());
        Ok(Self { policy: Mutex::new(policy), steps_since_reset: AtomicUsize::new(0), info, weights, weights_f16, max_robots, max_batch })
    }

    /// step(rgb_static, rgb_gripper, calib_static, calib_gripper, robot_obs, instruction) -> Action
    ///
    /// One control step.
    /// - rgb_static, rgb_gripper: numpy uint8 [H, W, 3], RGB, as captured (the runtime resizes);
    ///   read in place when C-contiguous, copied once otherwise. H x W must be the size of the
    ///   camera's calibration (CALVIN: 200 x 200 and 84 x 84).
    /// - calib_static, calib_gripper: `Camera` of this step (the gripper camera moves).
    /// - robot_obs: CALVIN robot_obs, float32 or float64 [15] (the model reads 0-5 and 14).
    /// - instruction: the language instruction (whitespace is stripped).
    ///
    /// Contiguous images are read while the GIL is released: do not write to them from another
    /// thread during the step. Concurrent steps on one Policy run one after the other.
    ///
    /// The GIL is released while the step runs. Raises ValueError naming the camera, the tensor
    /// or the field for bad input; DeviceLost / OutOfMemory for device faults. A step that fails
    /// does not advance the history.
    #[pyo3(signature = (rgb_static, rgb_gripper, calib_static, calib_gripper, robot_obs, instruction))]
    #[allow(clippy::too_many_arguments)]
    fn step(
        &self,
        py: Python<'_>,
        rgb_static: &Bound<'_, PyAny>,
        rgb_gripper: &Bound<'_, PyAny>,
        calib_static: &Bound<'_, PyAny>,
        calib_gripper: &Bound<'_, PyAny>,
        robot_obs: &Bound<'_, PyAny>,
        instruction: &Bound<'_, PyAny>,
    ) -> PyResult<PyAction> {
        let request = Request::convert(0, rgb_static, rgb_gripper, calib_static, calib_gripper, robot_obs, instruction)?;
        self.step_converted(py, &request)
    }

    /// step_robot(robot, rgb_static, rgb_gripper, calib_static, calib_gripper, robot_obs, instruction) -> Action
    ///
    /// One control step of `robot` (0..max_robots): `step`'s arguments, checks and exceptions,
    /// reading and extending that robot's history only (`step` is robot 0's step). ValueError
    /// naming the robot for an id that is not a slot.
    #[pyo3(signature = (robot, rgb_static, rgb_gripper, calib_static, calib_gripper, robot_obs, instruction))]
    #[allow(clippy::too_many_arguments)]
    fn step_robot(
        &self,
        py: Python<'_>,
        robot: &Bound<'_, PyAny>,
        rgb_static: &Bound<'_, PyAny>,
        rgb_gripper: &Bound<'_, PyAny>,
        calib_static: &Bound<'_, PyAny>,
        calib_gripper: &Bound<'_, PyAny>,
        robot_obs: &Bound<'_, PyAny>,
        instruction: &Bound<'_, PyAny>,
    ) -> PyResult<PyAction> {
        let request =
            Request::convert(robot_id("robot", robot)?, rgb_static, rgb_gripper, calib_static, calib_gripper, robot_obs, instruction)?;
        self.step_converted(py, &request)
    }

    /// step_batch(requests) -> list of Action or exception
    ///
    /// Several robots' steps, in the order given. Each request is a tuple (robot, rgb_static,
    /// rgb_gripper, calib_static, calib_gripper, robot_obs, instruction) or a dict with those
    /// keys, with `step_robot`'s arguments. Returns one entry per request: the Action, or, for a
    /// request that failed, the exception instance `step_robot` would have raised (ValueError /
    /// TypeError for that robot's bad input, DeviceLost, ...), returned, not raised, so one
    /// robot's bad input fails only its own entry and leaves its history as it was.
    ///
    /// Up to max_batch distinct robots run as one GPU submission (actions then agree with each
    /// robot stepping alone to about 1e-5 relative); with max_batch 1 they run one after another,
    /// bit-identical to `step_robot`. A robot listed twice steps twice. The GIL is released while
    /// the batch runs. Raises TypeError only when `requests` is not iterable.
    fn step_batch<'py>(&self, py: Python<'py>, requests: &Bound<'py, PyAny>) -> PyResult<Vec<Py<PyAny>>> {
        let converted: Vec<PyResult<Request<'py>>> = requests
            .try_iter()
            .map_err(|_| bad_type("requests", "expected a list of step requests"))?
            .enumerate()
            .map(|(i, entry)| entry.and_then(|e| Request::from_entry(i, &e)))
            .collect();
        let plain: Vec<Option<PlainRequest<'_>>> = converted.iter().map(|r| r.as_ref().ok().map(Request::plain)).collect();
        let stepped: Vec<Option<Result<Action, robouniview::Error>>> = py.detach(|| {
            let mut results: Vec<Option<Result<Action, robouniview::Error>>> = plain.iter().map(|_| None).collect();
            let mut batch = Vec::with_capacity(plain.len());
            let mut index = Vec::with_capacity(plain.len());
            for (i, r) in plain.iter().enumerate() {
                match r.as_ref().map(|r| r.observation().map(|o| (r.robot, o))) {
                    Some(Ok(entry)) => {
                        batch.push(entry);
                        index.push(i);
                    }
                    Some(Err(e)) => results[i] = Some(Err(e)),
                    None => {}
                }
            }
            let mut p = self.lock();
            for (i, result) in index.into_iter().zip(p.step_batch(&batch)) {
                results[i] = Some(result);
            }
            self.sync_steps(&p);
            results
        });
        converted
            .into_iter()
            .zip(stepped)
            .map(|(request, result)| {
                let result = match (request, result) {
                    (Err(e), _) => Err(e),
                    (Ok(_), Some(r)) => r.map_err(to_py),
                    (Ok(_), None) => Err(to_py(robouniview::Error::Gpu("a batch entry was not run".into()))),
                };
                match result {
                    Ok(action) => Ok(Py::new(py, PyAction::from(action))?.into_any()),
                    Err(e) => Ok(e.into_value(py).into_any()),
                }
            })
            .collect()
    }

    /// Start a new subtask: clears the LSTM state and the 12-step history.
    /// This is robot 0's reset (`reset_robot` for the others).
    fn reset(&self, py: Python<'_>) {
        py.detach(|| {
            let mut p = self.lock();
            p.reset();
            self.sync_steps(&p);
        });
    }

    /// Start a new subtask for `robot`: clears its LSTM history only. ValueError naming the
    /// robot for an id that is not a slot.
    fn reset_robot(&self, py: Python<'_>, robot: &Bound<'_, PyAny>) -> PyResult<()> {
        let robot = robot_id("robot", robot)?;
        py.detach(|| {
            let mut p = self.lock();
            let reset = p.reset_robot(robot);
            self.sync_steps(&p);
            reset
        })
        .map_err(to_py)
    }

    /// `robot`'s successful steps since its last reset (or the load). Waits for a step running
    /// in another thread. ValueError naming the robot for an id that is not a slot.
    fn robot_steps(&self, py: Python<'_>, robot: &Bound<'_, PyAny>) -> PyResult<usize> {
        let robot = robot_id("robot", robot)?;
        if robot >= self.max_robots {
            return Err(to_py(robouniview::Error::BadInput {
                what: "robot".into(),
                message: format!("id {robot} is not one of the {} robot slots chosen at load (0..{})", self.max_robots, self.max_robots),
            }));
        }
        Ok(py.detach(|| self.lock().robot_steps(robot)))
    }

    /// Robot slots chosen at load (ids 0..max_robots).
    #[getter]
    fn max_robots(&self) -> usize {
        self.max_robots
    }

    /// Robots one `step_batch` submission runs together, chosen at load (1..=max_robots).
    #[getter]
    fn max_batch(&self) -> usize {
        self.max_batch
    }

    /// Tests only: lose the device (as a driver reset would); the next step raises DeviceLost.
    fn _lose_device_for_tests(&self, py: Python<'_>) {
        py.detach(|| PolicyInfo::lose_device(&self.lock()));
    }

    /// Robot 0's successful steps since its last reset (or the load).
    #[getter]
    fn steps_since_reset(&self) -> usize {
        self.steps_since_reset.load(Ordering::Relaxed)
    }

    /// The adapter the policy runs on: dict with name, backend, device_type, driver, driver_info,
    /// kernels ("cpu" or "gpu" kernel family) and description (one line).
    #[getter]
    fn adapter<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (k, v) in &self.info.adapter {
            d.set_item(k, v)?;
        }
        Ok(d)
    }

    /// The model configuration of the weight file (vision, uvformer, petr, perceiver, cameras,
    /// decoder, policy), as a new dict (the JSON schema of docs/weights.md).
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        py.import("json")?.call_method1("loads", (&self.info.config_json,))
    }

    /// Milliseconds the load took.
    #[getter]
    fn load_ms(&self) -> f64 {
        self.info.load_ms
    }

    /// What the load noticed but did not fail on (unused tensors in the weight file).
    #[getter]
    fn load_warnings(&self) -> Vec<String> {
        self.info.load_warnings.clone()
    }

    /// The weight file's path.
    #[getter]
    fn weights(&self) -> &str {
        &self.weights
    }

    /// Whether the matmul weights are stored as float16 on the GPU.
    #[getter]
    fn weights_f16(&self) -> bool {
        self.weights_f16
    }

    fn __repr__(&self) -> String {
        let name = self.info.adapter.iter().find(|(k, _)| *k == "name").map(|(_, v)| v.as_str()).unwrap_or("?");
        format!("Policy(weights={:?}, adapter={:?}, weights_f16={})", self.weights, name, if self.weights_f16 { "True" } else { "False" })
    }
}

/// One step's action.
/// - arm: float32 [6], relative end-effector action in [-1, 1] (tanh): position (3), euler (3).
/// - gripper: +1.0 (open) or -1.0 (close): gripper_prob > 0.5.
/// - gripper_prob: the gripper head's sigmoid output.
/// - latency_ms: wall-clock time of the step inside the runtime.
/// - warnings: what the caller should know (a truncated instruction, a camera that sees none of
///   the workspace).
#[pyclass(name = "Action", module = "robouniview", frozen)]
pub struct PyAction {
    arm: [f32; 6],
    #[pyo3(get)]
    gripper: f32,
    #[pyo3(get)]
    gripper_prob: f32,
    #[pyo3(get)]
    latency_ms: f64,
    warnings: Vec<String>,
}

impl From<Action> for PyAction {
    fn from(a: Action) -> Self {
        Self { arm: a.arm, gripper: a.gripper, gripper_prob: a.gripper_prob, latency_ms: a.latency_ms, warnings: a.warnings }
    }
}

#[pymethods]
impl PyAction {
    /// float32 [6] (a new array at each access).
    #[getter]
    fn arm<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        PyArray1::from_slice(py, &self.arm)
    }

    #[getter]
    fn warnings(&self) -> Vec<String> {
        self.warnings.clone()
    }

    /// The 7 values CALVIN's `env.step` takes: arm (6), then gripper (+1 / -1), float32.
    fn as_array<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        let a = self.arm;
        PyArray1::from_slice(py, &[a[0], a[1], a[2], a[3], a[4], a[5], self.gripper])
    }

    fn __repr__(&self) -> String {
        let arm: Vec<String> = self.arm.iter().map(|v| format!("{v:.4}")).collect();
        format!(
            "Action(arm=[{}], gripper={:+}, gripper_prob={:.4}, latency_ms={:.2}, warnings={:?})",
            arm.join(", "),
            self.gripper,
            self.gripper_prob,
            self.latency_ms,
            self.warnings
        )
    }
}
