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
    /// A buffer or host allocation larger than the adapter or the address space allows, refused
    /// before anything is allocated: `what` names the tensor.
    TooLarge { what: String, message: String },
    /// A wgpu validation or driver error: a bug in the engine, reported instead of panicking.
    Gpu(String),
    /// An op was called with shapes or arguments it cannot take (a bug in the caller's stage,
    /// or a configuration the op does not support): `op` names the kernel wrapper.
    Shape { op: &'static str, message: String },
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
    /// A step's internals went NaN or infinite: `stage` is the first stage that did (in pipeline
    /// order), `later` the stages after it that did too. No action is returned and the history
    /// did not advance.
    NonFiniteStep { stage: String, later: Vec<String> },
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
                    write!(
                        f,
                        "; no adapter was found at all. Install a Vulkan driver; for the \
                        software adapter on Debian/Ubuntu: `apt-get install mesa-vulkan-drivers libvulkan1`"
                    )
                } else {
                    write!(f, "; available: {}", found.join("; "))
                }
            }
            Error::Device(m) => write!(f, "device request failed: {m}"),
            Error::DeviceLost(m) => write!(f, "GPU device lost: {m} (drop the runtime and load it again)"),
            Error::OutOfMemory(m) => write!(f, "out of GPU memory: {m}"),
            Error::TooLarge { what, message } => write!(f, "{what} is too large: {message}"),
            Error::Gpu(m) => write!(f, "GPU error: {m}"),
            Error::Shape { op, message } => write!(f, "{op}: {message}"),
            Error::Io { path, source } => write!(f, "{path}: {source}"),
            Error::Format { path, message } => write!(f, "{path}: {message}"),
            Error::MissingTensor { name } => write!(f, "missing tensor `{name}`"),
            Error::TensorShape { name, expected, found } => {
                write!(f, "tensor `{name}` has shape {}, expected {}", shape(found), shape(expected))
            }
            Error::TensorDtype { name, expected, found } => {
                write!(f, "tensor `{name}` has dtype {found}, expected {expected}")
            }
            Error::NonFinite { name } => write!(f, "tensor `{name}` contains NaN or Inf"),
            Error::NonFiniteStep { stage, later } => {
                write!(f, "the step's {stage} holds NaN or Inf")?;
                if !later.is_empty() {
                    write!(f, " (and so do: {})", later.join(", "))?;
                }
                write!(f, "; no action is returned and the history did not advance (check the weights and this step's inputs)")
            }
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

impl Error {
    /// A shape or argument error of the op `op`.
    pub fn shape(op: &'static str, message: impl Into<String>) -> Self {
        Error::Shape { op, message: message.into() }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Io { source, .. } => Some(source),
            Error::Many(errors) => errors.first().map(|e| e as &(dyn std::error::Error + 'static)),
            _ => None,
        }
    }
}

impl From<crate::preprocess::PreprocessError> for Error {
    fn from(e: crate::preprocess::PreprocessError) -> Self {
        Error::BadInput { what: "image".into(), message: e.to_string() }
    }
}
