//! Status codes, the per-thread last error, and the guard every entry point runs its body in
//! (no panic crosses the boundary).

use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::io::ErrorKind;
use std::panic::{catch_unwind, AssertUnwindSafe};

use robouniview::Error;

/// What a call did. `RV_OK` is 0; every other value is a failure whose message (the runtime's
/// own words, naming the argument, camera, tensor or file that is wrong) is
/// `rv_last_error_message()` on the same thread. New codes may be added in a minor version:
/// treat an unknown non-zero value as a failure.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum rv_status {
    /// Success.
    RV_OK = 0,
    /// An argument is wrong: a NULL pointer, a zero or overflowing size, a row stride shorter
    /// than the row, an instruction that is not UTF-8 or too long, a calibration that is not a
    /// camera, an image whose size is not its calibration's or the model's, a robot state with
    /// NaN, a robot id that is not a slot, an option out of range. Nothing was changed: a step
    /// that fails with it leaves the robot's history as it was.
    RV_INVALID_ARGUMENT = 1,
    /// A file (weights, tokenizer) could not be opened or read: missing, not permitted, an I/O
    /// error. The message names the path.
    RV_FILE = 2,
    /// A weight or tokenizer file is malformed: its header or metadata, its configuration (out
    /// of bounds, contradicting the tensors), a tensor that is missing, of the wrong shape or
    /// dtype, or holding NaN. The message names the tensor or field (several problems are
    /// listed together).
    RV_FORMAT = 3,
    /// No GPU adapter matches the backend and adapter name asked for, or the adapter refused
    /// the device. The message lists the adapters found (none: install a Vulkan driver).
    RV_NO_DEVICE = 4,
    /// The GPU device was lost (driver reset, GPU removed). The policy cannot step again:
    /// free it and load it again, on another adapter if this one is gone.
    RV_DEVICE_LOST = 5,
    /// A GPU or host allocation failed, or a buffer would be larger than the adapter or the
    /// address space allows. Load a smaller model, use `weights_f16`, or another adapter.
    RV_OUT_OF_MEMORY = 6,
    /// A step's internals went NaN or infinite (a broken model or an absurd input); the message
    /// names the first stage that did. No action is returned and the history did not advance.
    RV_NON_FINITE_STEP = 7,
    /// A bug in the engine, reported instead of a crash: a GPU validation error, or a panic
    /// caught at the boundary. A policy whose call panicked answers every later call with this
    /// status (free it and load it again); please report the message.
    RV_INTERNAL = 8,
}

/// The status names `rv_status_name` returns, indexed by code.
const NAMES: [&CStr; 9] = [
    c"RV_OK",
    c"RV_INVALID_ARGUMENT",
    c"RV_FILE",
    c"RV_FORMAT",
    c"RV_NO_DEVICE",
    c"RV_DEVICE_LOST",
    c"RV_OUT_OF_MEMORY",
    c"RV_NON_FINITE_STEP",
    c"RV_INTERNAL",
];

/// A failed call: its status and message.
#[derive(Debug)]
pub(crate) struct Failure {
    pub status: rv_status,
    pub message: String,
}

impl Failure {
    /// `RV_INVALID_ARGUMENT` with the message `{what}: {message}` (the runtime's `BadInput` form).
    pub fn invalid(what: &str, message: impl std::fmt::Display) -> Self {
        Self { status: rv_status::RV_INVALID_ARGUMENT, message: format!("{what}: {message}") }
    }

    /// `RV_INVALID_ARGUMENT`: `what` is NULL.
    pub fn null(what: &str) -> Self {
        Self::invalid(what, "is NULL")
    }

    /// `RV_INTERNAL` with `message`.
    pub fn internal(message: impl Into<String>) -> Self {
        Self { status: rv_status::RV_INTERNAL, message: message.into() }
    }
}

/// The status of a runtime error.
pub(crate) fn status_of(e: &Error) -> rv_status {
    use rv_status::*;
    match e {
        Error::BadInput { .. } => RV_INVALID_ARGUMENT,
        Error::Io { source, .. } => match source.kind() {
            ErrorKind::OutOfMemory => RV_OUT_OF_MEMORY,
            _ => RV_FILE,
        },
        Error::Format { .. }
        | Error::MissingTensor { .. }
        | Error::TensorShape { .. }
        | Error::TensorDtype { .. }
        | Error::NonFinite { .. }
        | Error::Config(_) => RV_FORMAT,
        // A weight file validated as a whole: its first problem decides (they are of one kind).
        Error::Many(errors) => errors.first().map_or(RV_FORMAT, status_of),
        Error::NoAdapter { .. } | Error::Device(_) => RV_NO_DEVICE,
        Error::DeviceLost(_) => RV_DEVICE_LOST,
        Error::OutOfMemory(_) | Error::TooLarge { .. } => RV_OUT_OF_MEMORY,
        Error::NonFiniteStep { .. } => RV_NON_FINITE_STEP,
        // `Gpu`, `Shape` (engine bugs) and any variant added later.
        _ => RV_INTERNAL,
    }
}

impl From<Error> for Failure {
    fn from(e: Error) -> Self {
        Self { status: status_of(&e), message: e.to_string() }
    }
}

/// A C string of `text`; a NUL inside it (a path or message can hold one only through a bug)
/// becomes U+FFFD so that nothing after it is lost.
pub(crate) fn c_string(text: impl Into<String>) -> CString {
    let text = text.into();
    CString::new(text).unwrap_or_else(|e| {
        let text = String::from_utf8_lossy(&e.into_vec()).replace('\0', "\u{fffd}");
        CString::new(text).unwrap_or_default()
    })
}

thread_local! {
    /// This thread's last failure message ("" after a call that succeeded).
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

/// Record `failure` as this thread's last error; returns its status.
pub(crate) fn fail(failure: Failure) -> rv_status {
    let message = c_string(failure.message);
    // `try_with`: a call from a thread that is being torn down still returns its status.
    let _ = LAST_ERROR.try_with(|m| *m.borrow_mut() = message);
    failure.status
}

/// Forget this thread's last error (a call that succeeds leaves "" behind).
fn clear() {
    let _ = LAST_ERROR.try_with(|m| {
        if let Ok(mut m) = m.try_borrow_mut() {
            if !m.as_bytes().is_empty() {
                *m = CString::default();
            }
        }
    });
}

/// This thread's last error message; valid until this thread's next call into the library.
pub(crate) fn last_error() -> *const c_char {
    static EMPTY: &CStr = c"";
    LAST_ERROR.try_with(|m| m.borrow().as_ptr()).unwrap_or(EMPTY.as_ptr())
}

/// The name of a status code.
pub(crate) fn name(status: i32) -> *const c_char {
    usize::try_from(status).ok().and_then(|i| NAMES.get(i)).map_or(c"RV_UNKNOWN_STATUS".as_ptr(), |n| n.as_ptr())
}

/// The text of a caught panic's payload.
pub(crate) fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "(no message)".to_string()
    }
}

/// Run an entry point's body: its failure, or a panic inside it, becomes a status and this
/// thread's last error; success clears the last error.
pub(crate) fn guard(function: &str, body: impl FnOnce() -> Result<(), Failure>) -> rv_status {
    clear();
    match catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(())) => rv_status::RV_OK,
        Ok(Err(failure)) => fail(failure),
        Err(payload) => fail(Failure::internal(format!(
            "{function}: internal error, a panic inside the library: {} (please report it)",
            panic_text(payload.as_ref())
        ))),
    }
}

/// [`guard`] for entry points that return a value instead of a status: `fallback` when the body
/// panics (the panic is this thread's last error).
pub(crate) fn guard_value<T>(function: &str, fallback: T, body: impl FnOnce() -> T) -> T {
    match catch_unwind(AssertUnwindSafe(body)) {
        Ok(v) => v,
        Err(payload) => {
            fail(Failure::internal(format!("{function}: internal error, a panic inside the library: {}", panic_text(payload.as_ref()))));
            fallback
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_follow_the_codes() {
        use rv_status::*;
        for (s, n) in [(RV_OK, "RV_OK"), (RV_INVALID_ARGUMENT, "RV_INVALID_ARGUMENT"), (RV_INTERNAL, "RV_INTERNAL")] {
            let got = unsafe { CStr::from_ptr(name(s as i32)) };
            assert_eq!(got.to_str().unwrap(), n);
        }
        assert_eq!(NAMES.len(), RV_INTERNAL as usize + 1);
        let unknown = unsafe { CStr::from_ptr(name(-1)) };
        assert_eq!(unknown.to_str().unwrap(), "RV_UNKNOWN_STATUS");
    }

    #[test]
    fn a_panic_is_a_status_and_a_message() {
        let prev = std::panic::take_hook();
        std::panic::set_hook(Box::new(|_| {}));
        let s = guard("rv_test", || panic!("boom {}", 7));
        std::panic::set_hook(prev);
        assert_eq!(s, rv_status::RV_INTERNAL);
        let m = unsafe { CStr::from_ptr(last_error()) }.to_str().unwrap().to_string();
        assert!(m.contains("rv_test") && m.contains("boom 7"), "{m}");
        assert_eq!(guard("rv_test", || Ok(())), rv_status::RV_OK);
        assert_eq!(unsafe { CStr::from_ptr(last_error()) }.to_bytes(), b"");
    }

    #[test]
    fn nul_inside_a_message_is_kept_visible() {
        assert_eq!(c_string("a\0b").to_str().unwrap(), "a\u{fffd}b");
    }
}
