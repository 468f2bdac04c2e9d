"""Type stubs of the native module (Rust, pyo3). Re-exported by `robouniview`."""

import os
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str
ROBOT_OBS_LEN: int
"""Length of CALVIN's robot_obs (15)."""

_Matrix = Union[npt.ArrayLike, Sequence[Sequence[float]]]
_Path = Union[str, "os.PathLike[str]"]
_RobotObs = Union[npt.NDArray[np.float32], npt.NDArray[np.float64], Sequence[float]]
_StepRequest = Union[
    Tuple[int, npt.NDArray[np.uint8], npt.NDArray[np.uint8], "Camera", "Camera", _RobotObs, str],
    Mapping[str, Any],
]

class DeviceError(RuntimeError):
    """The GPU could not be used: no adapter matched, the device request failed, or a device
    fault (the subclasses DeviceLost and OutOfMemory)."""

class DeviceLost(DeviceError):
    """The GPU device was lost (driver reset, GPU removed). Drop the Policy and load it again,
    on another adapter if this one is gone."""

class OutOfMemory(DeviceError):
    """A GPU allocation failed."""

class Camera:
    """A camera calibration: extrinsic E (world -> camera, OpenCV axes: x right, y down, z
    forward, 4x4, metres), intrinsic K (3x3, pixels of the image as captured, zero distortion)
    and the image size the calibration is for. Pass one per camera to every `Policy.step`: the
    gripper camera moves with the arm."""

    def __init__(self, extrinsic: _Matrix, intrinsic: _Matrix, width: int, height: int) -> None:
        """A 4x4 and a 3x3 matrix (numpy arrays or nested sequences of numbers) and the image
        size in pixels. ValueError (naming the matrix) for a wrong shape or a negative size; the
        values are checked at each step (see `validate`)."""

    @staticmethod
    def from_calvin(view_matrix: Union[Sequence[float], npt.ArrayLike], fov: float, width: int, height: int) -> "Camera":
        """From CALVIN / PyBullet: the 16-value OpenGL view matrix as PyBullet returns it
        (`computeViewMatrix`, column-major), the vertical field of view in degrees and the image
        size. E = reshape(view_matrix, (4, 4)).T with rows 1 and 2 negated (OpenGL -> OpenCV
        axes), K = [[f, 0, H/2], [0, f, H/2], [0, 0, 1]] with f = H / (2 tan(fov / 2)): what the
        authors' CALVIN evaluation builds. A 4x4 array is read row by row (as
        `np.reshape(view_matrix, (4, 4))`)."""

    @staticmethod
    def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float], fov: float, width: int, height: int) -> "Camera":
        """PyBullet's `computeViewMatrix(eye, target, up)` (rounded to float32 as PyBullet
        does), then `from_calvin`."""

    @staticmethod
    def calvin_static() -> "Camera":
        """CALVIN's static camera (fov 10 degrees, 200 x 200)."""

    @staticmethod
    def example_gripper() -> "Camera":
        """A gripper camera pose above the table (fov 75 degrees, 84 x 84), for examples."""

    def validate(self, role: str = "camera") -> None:
        """Raise ValueError naming `role` if the calibration would give garbage: NaN or Inf,
        an empty image, a singular K, a bottom row of E other than [0, 0, 0, 1], a rotation that
        is not orthonormal. `Policy.step` runs the same checks."""

    @property
    def extrinsic(self) -> npt.NDArray[np.float64]:
        """E, float64 [4, 4] (a copy)."""

    @property
    def intrinsic(self) -> npt.NDArray[np.float64]:
        """K, float64 [3, 3] (a copy)."""

    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    def __eq__(self, other: object) -> bool: ...

class Action:
    """One step's action."""

    @property
    def arm(self) -> npt.NDArray[np.float32]:
        """float32 [6]: relative end-effector action in [-1, 1] (tanh), position (3) then euler
        angles (3). A new array at each access."""

    @property
    def gripper(self) -> float:
        """+1.0 (open) or -1.0 (close): gripper_prob > 0.5."""

    @property
    def gripper_prob(self) -> float:
        """The gripper head's sigmoid output."""

    @property
    def latency_ms(self) -> float:
        """Wall-clock time of the step inside the runtime, in milliseconds."""

    @property
    def warnings(self) -> List[str]:
        """What the caller should know: a truncated instruction, a camera that sees none of the
        workspace."""

    def as_array(self) -> npt.NDArray[np.float32]:
        """The 7 values CALVIN's `env.step` takes: arm (6), then gripper (+1 / -1), float32."""

class Policy:
    """The RoboUniView policy on a GPU (or the software adapter), loaded from a `.safetensors`
    weight file with its configuration in the metadata."""

    def __init__(
        self,
        weights: _Path,
        tokenizer: Optional[_Path] = None,
        backend: str = "auto",
        adapter: Optional[str] = None,
        weights_f16: bool = False,
        max_robots: int = 1,
        max_batch: int = 1,
        own_device: bool = False,
    ) -> None:
        """Load a weight file (the GIL is released while it loads). Policies of one process
        loaded with the same backend and adapter share one device and its compiled kernels;
        own_device=True gives this one a device of its own (isolates a device fault).

        - tokenizer: a `tokenizer.json`; None takes the one embedded in the weight file.
        - backend: "auto" (a discrete GPU, then an integrated one, then the software adapter),
          "vulkan", "gl", "metal" or "dx12".
        - adapter: a case-insensitive substring of the adapter name; None takes the best one.
        - weights_f16: store the matmul weights as float16 on the GPU (half the memory; floats
          then agree with float32 weights to 5e-2 relative instead of 1e-4).
        - max_robots: robot slots (ids 0..max_robots, at most 1024), each with its own LSTM
          history, for `step_robot`, `reset_robot` and `step_batch`.
        - max_batch: robots one `step_batch` submission runs together (buffers sized at load;
          at least 1, a value above max_robots is clamped to it).

        Raises FileNotFoundError for a missing file, ValueError for a malformed weight file or
        tokenizer (naming the tensor or field) or an unknown backend, DeviceError when no adapter
        matches."""

    def step(
        self,
        rgb_static: npt.NDArray[np.uint8],
        rgb_gripper: npt.NDArray[np.uint8],
        calib_static: Camera,
        calib_gripper: Camera,
        robot_obs: _RobotObs,
        instruction: str,
    ) -> Action:
        """One control step (robot 0's); the GIL is released while it runs.

        - rgb_static, rgb_gripper: uint8 [H, W, 3], RGB, as captured (the runtime resizes); read
          in place when C-contiguous, copied once otherwise. H x W must be the size of the
          camera's calibration (CALVIN: 200 x 200 and 84 x 84).
        - calib_static, calib_gripper: this step's calibrations.
        - robot_obs: CALVIN robot_obs, float32 or float64 [15] (the model reads 0-5 and 14).
        - instruction: the language instruction (surrounding whitespace is stripped).

        Contiguous images are read while the GIL is released: do not write to them from another
        thread during the step. Concurrent steps on one Policy run one after the other.

        Raises ValueError naming the camera, the tensor or the field for bad input (TypeError for
        an argument of the wrong kind), DeviceLost / OutOfMemory for device faults. A step that
        fails does not advance the history."""

    def step_robot(
        self,
        robot: int,
        rgb_static: npt.NDArray[np.uint8],
        rgb_gripper: npt.NDArray[np.uint8],
        calib_static: Camera,
        calib_gripper: Camera,
        robot_obs: _RobotObs,
        instruction: str,
    ) -> Action:
        """One control step of `robot` (0..max_robots): `step`'s arguments, checks and
        exceptions, reading and extending that robot's history only. ValueError naming the robot
        for an id that is not a slot."""

    def step_batch(self, requests: Sequence[_StepRequest]) -> List[Union[Action, Exception]]:
        """Several robots' steps, in the order given; the GIL is released while they run.

        Each request is a tuple (robot, rgb_static, rgb_gripper, calib_static, calib_gripper,
        robot_obs, instruction) or a dict with those keys (`step_robot`'s arguments). Returns one
        entry per request: its Action, or the exception instance `step_robot` would have raised
        for it (ValueError / TypeError for bad input, DeviceLost, ...), returned rather than
        raised, so one robot's bad input fails only its own entry and leaves its history as it
        was. Up to max_batch distinct robots run as one GPU submission (actions agree with each
        robot stepping alone to about 1e-5 relative); with max_batch 1 they run one after
        another, bit-identical to `step_robot`. A robot listed twice steps twice. Raises
        TypeError only when `requests` is not iterable."""

    def reset(self) -> None:
        """Start a new subtask (robot 0's): clears the LSTM state and the 12-step history."""

    def reset_robot(self, robot: int) -> None:
        """Start a new subtask for `robot`: clears its history only. ValueError naming the robot
        for an id that is not a slot."""

    def robot_steps(self, robot: int) -> int:
        """`robot`'s successful steps since its last reset (or the load); waits for a step running
        in another thread. ValueError naming the robot for an id that is not a slot."""

    @property
    def max_robots(self) -> int:
        """Robot slots chosen at load (ids 0..max_robots)."""

    @property
    def max_batch(self) -> int:
        """Robots one `step_batch` submission runs together (1..max_robots)."""

    @property
    def steps_since_reset(self) -> int:
        """Robot 0's successful steps since its last reset (or the load)."""

    @property
    def adapter(self) -> Dict[str, str]:
        """The adapter: name, backend, device_type, driver, driver_info, kernels ("cpu" or
        "gpu" kernel family) and description (one line)."""

    @property
    def config(self) -> Dict[str, Any]:
        """The model configuration of the weight file (vision, uvformer, petr, perceiver,
        cameras, decoder, policy), as a new dict."""

    @property
    def load_ms(self) -> float:
        """Milliseconds the load took."""

    @property
    def load_warnings(self) -> List[str]:
        """What the load noticed but did not fail on (unused tensors in the weight file)."""

    @property
    def weights(self) -> str:
        """The weight file's path."""

    @property
    def weights_f16(self) -> bool:
        """Whether the matmul weights are stored as float16 on the GPU."""
