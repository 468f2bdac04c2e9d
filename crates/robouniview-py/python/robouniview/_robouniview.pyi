"""Type stubs of the native module (Rust, pyo3). Re-exported by `robouniview`."""

import os
from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

__version__: str
ROBOT_OBS_LEN: int
"""Length of CALVIN's robot_obs (15)."""

_Matrix = Union[npt.ArrayLike, Sequence[Sequence[float]]]
_Path = Union[str, "os.PathLike[str]"]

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
    ) -> None:
        """Load a weight file (the GIL is released while it loads).

        - tokenizer: a `tokenizer.json`; None takes the one embedded in the weight file.
        - backend: "auto" (a discrete GPU, then an integrated one, then the software adapter),
          "vulkan", "gl", "metal" or "dx12".
        - adapter: a case-insensitive substring of the adapter name; None takes the best one.
        - weights_f16: store the matmul weights as float16 on the GPU (half the memory; floats
          then agree with float32 weights to 5e-2 relative instead of 1e-4).

        Raises FileNotFoundError for a missing file, ValueError for a malformed weight file or
        tokenizer (naming the tensor or field) or an unknown backend, DeviceError when no adapter
        matches."""

    def step(
        self,
        rgb_static: npt.NDArray[np.uint8],
        rgb_gripper: npt.NDArray[np.uint8],
        calib_static: Camera,
        calib_gripper: Camera,
        robot_obs: Union[npt.NDArray[np.float32], npt.NDArray[np.float64], Sequence[float]],
        instruction: str,
    ) -> Action:
        """One control step; the GIL is released while it runs.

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

    def reset(self) -> None:
        """Start a new subtask: clears the LSTM state and the 12-step history."""

    @property
    def steps_since_reset(self) -> int:
        """Successful steps since the last reset (or the load)."""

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
