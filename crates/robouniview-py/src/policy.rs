//! `robouniview.Policy` and `robouniview.Action`: `Policy::load` once, `step` every control step
//! (the GIL released while it runs), `reset` at the start of each subtask.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, MutexGuard};

use numpy::PyArray1;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use robouniview::gpu::{BackendChoice, GpuOptions};
use robouniview::ops::WeightStorage;
use robouniview::policy::{Observation, Policy, PolicyOptions};
use robouniview::preprocess::RgbImage;

use crate::camera::PyCamera;
use crate::convert;
use crate::errors::{bad_input, to_py};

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
        p.gpu().device.destroy();
    }
}

/// The RoboUniView policy on a GPU (or the software adapter), loaded from a `.safetensors` weight
/// file with its configuration in the metadata.
///
/// Policy(weights, tokenizer=None, backend="auto", adapter=None, weights_f16=False)
///
/// - weights: path of the weight file.
/// - tokenizer: path of a `tokenizer.json`; None takes the one embedded in the weight file.
/// - backend: "auto" (a discrete GPU, then an integrated one, then the software adapter),
///   "vulkan", "gl", "metal" or "dx12".
/// - adapter: a case-insensitive substring of the adapter name, or None for the best one.
/// - weights_f16: store the matmul weights as float16 on the GPU (half the memory; floats then
///   agree with the float32 weights to 5e-2 relative instead of 1e-4).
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
}

#[pymethods]
impl PyPolicy {
    #[new]
    #[pyo3(signature = (weights, tokenizer = None, backend = "auto".to_string(), adapter = None, weights_f16 = false))]
    fn new(
        py: Python<'_>,
        weights: PathBuf,
        tokenizer: Option<PathBuf>,
        backend: String,
        adapter: Option<String>,
        weights_f16: bool,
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
            gpu: GpuOptions { backend, adapter_filter: adapter, ..Default::default() },
            weight_storage: if weights_f16 { WeightStorage::F16 } else { WeightStorage::F32 },
            ..Default::default()
        };
        // Loading compiles pipelines and uploads the weights: other Python threads keep running.
        let policy = py.detach(|| Policy::load(&weights, tokenizer.as_deref(), &options)).map_err(to_py)?;
        let info = PolicyInfo::of(&policy);
        Ok(Self { policy: Mutex::new(policy), steps_since_reset: AtomicUsize::new(0), info, weights, weights_f16 })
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
        calib_static: &Bound<'_, PyCamera>,
        calib_gripper: &Bound<'_, PyCamera>,
        robot_obs: &Bound<'_, PyAny>,
        instruction: String,
    ) -> PyResult<PyAction> {
        let (ws, hs, static_px) = convert::image("static camera image", rgb_static)?;
        let (wg, hg, gripper_px) = convert::image("gripper camera image", rgb_gripper)?;
        let obs = convert::robot_obs("robot state", robot_obs)?;
        let (cs, cg) = (&calib_static.get().inner, &calib_gripper.get().inner);
        let (sb, gb) = (static_px.bytes(), gripper_px.bytes());
        let action = py
            .detach(|| {
                let observation = Observation {
                    rgb_static: RgbImage::new("static camera image", ws, hs, sb)?,
                    rgb_gripper: RgbImage::new("gripper camera image", wg, hg, gb)?,
                    calib_static: cs,
                    calib_gripper: cg,
                    robot_obs: &obs,
                    instruction: &instruction,
                };
                let action = self.lock().step(&observation)?;
                self.steps_since_reset.fetch_add(1, Ordering::Relaxed);
                Ok::<_, robouniview::Error>(action)
            })
            .map_err(to_py)?;
        Ok(PyAction {
            arm: action.arm,
            gripper: action.gripper,
            gripper_prob: action.gripper_prob,
            latency_ms: action.latency_ms,
            warnings: action.warnings,
        })
    }

    /// Start a new subtask: clears the LSTM state and the 12-step history.
    fn reset(&self, py: Python<'_>) {
        py.detach(|| {
            self.lock().reset();
            self.steps_since_reset.store(0, Ordering::Relaxed);
        });
    }

    /// Tests only: lose the device (as a driver reset would); the next step raises DeviceLost.
    fn _lose_device_for_tests(&self, py: Python<'_>) {
        py.detach(|| PolicyInfo::lose_device(&self.lock()));
    }

    /// Successful steps since the last reset (or the load).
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
