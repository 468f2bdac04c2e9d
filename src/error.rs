//! One error type for the whole crate. Every variant names the thing that is wrong, so a robot
//! operator can act on the message without reading the source.

use std::fmt;

#[derive(Debug)]
pub enum Error {
    /// No adapter matched the requested backend / name filter.
    NoAdapter { request: String, found: Vec<String> },
    /// The adapter refused the device request.
    Device(String),
    /// The device was lost (driver reset, GPU removed). Recreate the runtime to recover.
    DeviceLost(String),
    /// A GPU allocation failed.
    OutOfMemory(String),
    /// A wgpu validation error: a bug in the engine, reported instead of panicking.
    Gpu(String),
    /// A file could not be read.
    Io { path: String, source: std::io::Error },
    /// A weight or fixture file is malformed (header, metadata, configuration).
    Format { path: String, message: String },
    /// A tensor the model needs is absent.
    MissingTensor { name: String },
    /// A tensor has the wrong shape.
    TensorShape { name: String, expected: Vec<usize>, found: Vec<usize> },
    /// A tensor has the wrong dtype.
    TensorDtype { name: String, expected: String, found: String },
    /// A tensor contains NaN or Inf.
    NonFinite { name: String },
    /// Several problems found at once (a weight file is validated as a whole).
    Many(Vec<Error>),
    /// The configuration is invalid or contradicts the tensors.
    Config(String),
    /// Caller input is wrong: `what` names the input (camera, robot state, ...).
    BadInput { what: String, message: String },
}

pub type Result<T> = std::result::Result<T, Error>;

fn shape(s: &[usize]) -> String {
    let parts: Vec<String> = s.iter().map(|d| d.to_string()).collect();
    format!("[{}]", parts.join(", "))
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::NoAdapter { request, found } => {
                write!(f, "no GPU adapter matches {request}")?;
                if found.is_empty() {
                    write!(f, "; no adapter was found at all. Install a Vulkan driver; for the \
                        software adapter on Debian/Ubuntu: `apt-get install mesa-vulkan-drivers libvulkan1`")
                } else {
                    write!(f, "; available: {}", found.join("; "))
                }
            }
            Error::Device(m) => write!(f, "device request failed: {m}"),
            Error::DeviceLost(m) => write!(f, "GPU device lost: {m} (drop the runtime and load it again)"),
            Error::OutOfMemory(m) => write!(f, "out of GPU memory: {m}"),
            Error::Gpu(m) => write!(f, "GPU error: {m}"),
            Error::Io { path, source } => write!(f, "{path}: {source}"),
            Error::Format { path, message } => write!(f, "{path}: {message}"),
            Error::MissingTensor { name } => write!(f, "missing tensor `{name}`"),
            Error::TensorShape { name, expected, found } => write!(
                f,
                "tensor `{name}` has shape {}, expected {}",
                shape(found),
                shape(expected)
            ),
            Error::TensorDtype { name, expected, found } => {
                write!(f, "tensor `{name}` has dtype {found}, expected {expected}")
            }
            Error::NonFinite { name } => write!(f, "tensor `{name}` contains NaN or Inf"),
            Error::Many(errors) => {
                write!(f, "{} problems:", errors.len())?;
                for e in errors {
                    write!(f, "\n  - {e}")?;
                }
                Ok(())
            }
            Error::Config(m) => write!(f, "configuration: {m}"),
            Error::BadInput { what, message } => write!(f, "{what}: {message}"),
        }
    }
}

impl std::error::Error for Error {}

impl From<crate::preprocess::PreprocessError> for Error {
    fn from(e: crate::preprocess::PreprocessError) -> Self {
        Error::BadInput { what: "image".into(), message: e.to_string() }
    }
}
