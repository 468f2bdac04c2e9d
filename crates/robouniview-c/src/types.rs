//! The structs that cross the boundary. Inputs point into the caller's memory, which the library
//! reads during the call only and never keeps; outputs are written into the caller's structs.

use std::ffi::c_char;

/// A GPU backend for `rv_load_options.backend`: one of the `RV_BACKEND_*` values.
pub type rv_backend = u32;

/// A discrete GPU, then an integrated GPU, then the software adapter, on any backend.
pub const RV_BACKEND_AUTO: rv_backend = 0;
/// Vulkan only (Linux, Windows, Android; the software adapter Mesa lavapipe is a Vulkan one).
pub const RV_BACKEND_VULKAN: rv_backend = 1;
/// OpenGL ES / WebGL only.
pub const RV_BACKEND_GL: rv_backend = 2;
/// Metal only (macOS, iOS).
pub const RV_BACKEND_METAL: rv_backend = 3;
/// Direct3D 12 only (Windows).
pub const RV_BACKEND_DX12: rv_backend = 4;

/// Values of `rv_observation.robot_obs`: CALVIN's robot state.
pub const RV_ROBOT_OBS_LEN: usize = 15;
/// Values of `rv_action.arm`.
pub const RV_ARM_DIMS: usize = 6;
/// The longest instruction a step takes, in bytes. The prompt keeps at most 32 tokens (a longer
/// one is truncated with a warning); an instruction beyond this limit is refused as
/// `RV_INVALID_ARGUMENT` instead of being tokenised whole.
pub const RV_MAX_INSTRUCTION_BYTES: usize = 65536;
/// The most robot slots (`max_robots`) and robots per batch (`max_batch`) a policy takes.
pub const RV_MAX_ROBOTS: usize = 1024;

/// How `rv_policy_load` loads a policy. Start from `rv_load_options_default()` and set the fields
/// you need: new fields get their default there. Strings are NUL-terminated UTF-8, read during
/// the call only.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct rv_load_options {
    /// Path of the weight file (`.safetensors` with the configuration in its metadata).
    /// Required.
    pub weights: *const c_char,
    /// Path of a `tokenizer.json`, or NULL (the default) for the one the weight file embeds.
    pub tokenizer: *const c_char,
    /// `RV_BACKEND_AUTO` (the default) or one backend.
    pub backend: rv_backend,
    /// A case-insensitive substring of the adapter's name, or NULL (the default) for the best
    /// adapter of the backend.
    pub adapter: *const c_char,
    /// Store the matmul weights as f16 on the GPU: half the weight memory and traffic, f32
    /// sums; floats then agree with the f32 weights to 5e-2 relative instead of 1e-4 (gripper
    /// decisions stay exact). Default false.
    pub weights_f16: bool,
    /// Robot slots, ids 0..max_robots, each with its own LSTM history (0 or 1: one robot, the
    /// default; at most `RV_MAX_ROBOTS`).
    pub max_robots: usize,
    /// Robots one `rv_policy_step_batch` submission runs together (0 or 1, the default: one
    /// after another; clamped to `max_robots`; at most `RV_MAX_ROBOTS`). Buffers for it are
    /// sized at load.
    pub max_batch: usize,
}

/// An RGB8 image in the caller's memory: `height` rows of `width` pixels of 3 bytes (R, G, B),
/// row `y` starting at `data + y * stride`. Read during the call only; copied once when rows are
/// not contiguous (`stride` > `width * 3`), read in place otherwise.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct rv_image {
    /// The first row's first byte. Must not be NULL.
    pub data: *const u8,
    /// Pixels per row (> 0; must be the calibration's width).
    pub width: usize,
    /// Rows (> 0; must be the calibration's height).
    pub height: usize,
    /// Bytes from one row's start to the next: 0 for `width * 3` (contiguous rows), else at
    /// least `width * 3` (a padded or cropped buffer; ROS `sensor_msgs/Image.step`). The memory
    /// must hold `(height - 1) * stride + width * 3` bytes.
    pub stride: usize,
}

/// A camera calibration: extrinsic (world -> camera, OpenCV axes: x right, y down, z forward,
/// metres), intrinsic (pixels of the image as passed, no distortion) and the image size it is
/// for. Passed every step: the gripper camera moves with the arm.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct rv_camera {
    /// The 4x4 extrinsic matrix, row-major (`extrinsic[4 * row + col]`); the bottom row must be
    /// 0, 0, 0, 1 and the rotation orthonormal.
    pub extrinsic: [f64; 16],
    /// The 3x3 intrinsic matrix K, row-major (`intrinsic[3 * row + col]`; ROS
    /// `sensor_msgs/CameraInfo.k`); positive focal lengths.
    pub intrinsic: [f64; 9],
    /// Image width the calibration is for, pixels.
    pub width: usize,
    /// Image height the calibration is for, pixels.
    pub height: usize,
}

/// One control step's input. Every pointer is read during the call only.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct rv_observation {
    /// The static camera's image (the model's `cameras.static` size, 200 x 200 in CALVIN).
    pub rgb_static: rv_image,
    /// The gripper (wrist) camera's image (`cameras.gripper`, 84 x 84 in CALVIN).
    pub rgb_gripper: rv_image,
    /// The static camera's calibration. Must not be NULL.
    pub calib_static: *const rv_camera,
    /// The gripper camera's calibration of this step. Must not be NULL.
    pub calib_gripper: *const rv_camera,
    /// `RV_ROBOT_OBS_LEN` (15) floats, CALVIN `robot_obs`: tcp position (3), tcp euler angles
    /// (3), gripper width, 7 joint angles, gripper action (+1 open / -1 closed); finite. Must not
    /// be NULL.
    pub robot_obs: *const f32,
    /// The instruction, UTF-8, `instruction_len` bytes, not NUL-terminated (a NUL byte is part
    /// of the text). May be NULL when `instruction_len` is 0 (an empty instruction, which runs
    /// with a warning).
    pub instruction: *const c_char,
    /// Bytes of `instruction`, at most `RV_MAX_INSTRUCTION_BYTES`.
    pub instruction_len: usize,
}

/// One entry of `rv_policy_step_batch`: a robot slot and its observation.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct rv_batch_entry {
    /// The robot slot, 0..max_robots.
    pub robot: usize,
    /// That robot's observation.
    pub observation: rv_observation,
}

/// A step's action. On a failed step every field is 0 (no motion, no gripper command).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct rv_action {
    /// Relative end-effector action in [-1, 1] (tanh): position (3), orientation (3).
    pub arm: [f32; 6],
    /// The gripper command: +1 open, -1 close (`gripper_prob` > 0.5 opens).
    pub gripper: f32,
    /// The gripper head's sigmoid output.
    pub gripper_prob: f32,
    /// Wall-clock milliseconds of the step inside the runtime (of a batch: from its start to
    /// its submission's readback, shared by the robots of one submission).
    pub latency_ms: f64,
    /// Warnings of this step (a truncated or empty instruction, a camera that sees none of the
    /// workspace grid): read them with `rv_policy_warning`. Usually 0.
    pub warning_count: usize,
}

/// What a loaded policy tells about itself. The strings are owned by the policy: valid until
/// `rv_policy_free`, never changed before.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct rv_policy_info {
    /// The adapter in words: name, backend, device type, driver
    /// (`llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan, Cpu, driver llvmpipe Mesa 22.3.6 ...)`).
    pub adapter: *const c_char,
    /// The adapter's name.
    pub adapter_name: *const c_char,
    /// The backend it runs on: `Vulkan`, `Gl`, `Metal` or `Dx12`.
    pub backend: *const c_char,
    /// `DiscreteGpu`, `IntegratedGpu`, `VirtualGpu`, `Cpu` (a software adapter) or `Other`.
    pub device_type: *const c_char,
    /// The driver's name and version.
    pub driver: *const c_char,
    /// The matmul kernel tier chosen for the adapter: `cpu`, `gpu`, `gpu-f16` or `gpu-coop`.
    pub kernels: *const c_char,
    /// The configuration the policy runs (the weight file's, with the options applied), JSON.
    pub config_json: *const c_char,
    /// Robot slots chosen at load (ids 0..max_robots).
    pub max_robots: usize,
    /// Robots one batch submission runs together, chosen at load (1..=max_robots).
    pub max_batch: usize,
    /// Whether the matmul weights are stored as f16 on the GPU.
    pub weights_f16: bool,
    /// Milliseconds the load took.
    pub load_ms: f64,
    /// What the load noticed but did not fail on (unused tensors, tokenizer settings switched
    /// off): read them with `rv_policy_load_warning`.
    pub load_warning_count: usize,
}
