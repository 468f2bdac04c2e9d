//! Rust errors as Python exceptions, with the Rust messages unchanged (they name the camera, the
//! tensor or the input that is wrong).
//!
//! | `robouniview::Error` | Python |
//! | --- | --- |
//! | `BadInput`, `Format`, `MissingTensor`, `TensorShape`, `TensorDtype`, `NonFinite`, `Many`, `Config` | `ValueError` |
//! | `Io` (file not found / permission denied / other) | `FileNotFoundError` / `PermissionError` / `OSError` |
//! | `DeviceLost` | `robouniview.DeviceLost` |
//! | `OutOfMemory` | `robouniview.OutOfMemory` |
//! | `NoAdapter`, `Device` | `robouniview.DeviceError` |
//! | `Gpu`, `Shape` (an engine bug, reported instead of a panic), anything else | `RuntimeError` |

use std::io::ErrorKind;

use pyo3::create_exception;
use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyPermissionError, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use robouniview::Error;

create_exception!(
    robouniview,
    DeviceError,
    PyRuntimeError,
    "The GPU could not be used: no adapter matched, the device request failed, or a device fault \
     (the subclasses DeviceLost and OutOfMemory)."
);
create_exception!(
    robouniview,
    DeviceLost,
    DeviceError,
    "The GPU device was lost (driver reset, GPU removed). Drop the Policy and load it again, on \
     another adapter if this one is gone."
);
create_exception!(
    robouniview,
    OutOfMemory,
    DeviceError,
    "A GPU allocation failed. Load a smaller model, use weights_f16=True, or pick another adapter."
);

/// The Python exception for a runtime error, with the same message.
pub fn to_py(e: Error) -> PyErr {
    let message = e.to_string();
    match &e {
        Error::DeviceLost(_) => DeviceLost::new_err(message),
        Error::OutOfMemory(_) => OutOfMemory::new_err(message),
        Error::NoAdapter { .. } | Error::Device(_) => DeviceError::new_err(message),
        Error::Io { source, .. } => match source.kind() {
            ErrorKind::NotFound => PyFileNotFoundError::new_err(message),
            ErrorKind::PermissionDenied => PyPermissionError::new_err(message),
            _ => PyOSError::new_err(message),
        },
        Error::BadInput { .. }
        | Error::Format { .. }
        | Error::MissingTensor { .. }
        | Error::TensorShape { .. }
        | Error::TensorDtype { .. }
        | Error::NonFinite { .. }
        | Error::Many(_)
        | Error::Config(_) => PyValueError::new_err(message),
        // `Gpu`, `Shape`, and any variant added later.
        _ => PyRuntimeError::new_err(message),
    }
}

/// `ValueError("{what}: {message}")`, the form of the runtime's `Error::BadInput`.
pub fn bad_input(what: &str, message: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(format!("{what}: {message}"))
}

/// `TypeError("{what}: {message}")`: an argument of the wrong Python type.
pub fn bad_type(what: &str, message: impl std::fmt::Display) -> PyErr {
    PyTypeError::new_err(format!("{what}: {message}"))
}

/// Tests only: raise the exception a runtime error of `kind` becomes (the device faults cannot be
/// provoked on demand from Python, except a lost device).
#[pyfunction]
pub fn _raise_error_for_tests(kind: String, message: String) -> PyResult<()> {
    let e = match kind.as_str() {
        "DeviceLost" => Error::DeviceLost(message),
        "OutOfMemory" => Error::OutOfMemory(message),
        "Device" => Error::Device(message),
        "Gpu" => Error::Gpu(message),
        "Config" => Error::Config(message),
        "NotFound" => Error::Io { path: message, source: std::io::Error::from(ErrorKind::NotFound) },
        other => return Err(PyValueError::new_err(format!("unknown error kind `{other}`"))),
    };
    Err(to_py(e))
}
