"""CALVIN evaluation with the robouniview runtime.

`RoboUniViewModel` is a drop-in model for the CALVIN benchmark's evaluation harness
(`calvin_agent/evaluation/evaluate_policy.py`: `model.reset()` at the start of each subtask, then
`action = model.step(obs, lang_annotation)` and `env.step(action)` for up to 360 steps).

It reads what the authors' evaluation wrapper (RoboUniView's `robouniview/eval/eval_utils.py`,
`ModelWrapper.step`) reads, the same way:

- images: `obs["rgb_obs"]["rgb_static"]` (200 x 200) and `obs["rgb_obs"]["rgb_gripper"]`
  (84 x 84), uint8 RGB as calvin_env renders them (`rgb[:, :, :3]` of PyBullet's RGBA buffer,
  a strided view: the runtime copies it once);
- robot state: `obs["robot_obs"]` (15 values);
- calibrations, from the environment's cameras (`env.cameras`, calvin_env's `StaticCamera` and
  `GripperCamera`), rebuilt at every step:
  - static camera: its `viewMatrix` (set once by `p.computeViewMatrix(cameraEyePosition=look_from,
    cameraTargetPosition=look_at, cameraUpVector=up_vector)` in calvin_env) and its `fov`,
    `width`, `height`;
  - gripper camera: the view matrix of the gripper camera link's current pose, with the calls of
    calvin_env's `GripperCamera.render` and the authors' `get_gripper_camera_view_matrix`:
    `p.getLinkState(bodyUniqueId=cam.robot_uid, linkIndex=cam.gripper_cam_link,
    physicsClientId=cam.cid)[:2]` -> position, quaternion;
    `p.getMatrixFromQuaternion(orn)` reshaped to 3 x 3 -> the link axes are its columns;
    `p.computeViewMatrix(pos, pos + y_axis, -z_axis)`;
  - then, for both, E = reshape(view_matrix, (4, 4)).T with rows 1 and 2 negated and
    K = [[f, 0, H/2], [0, f, H/2], [0, 0, 1]], f = H / (2 tan(fov / 2)) (`Camera.from_calvin`),
    zero distortion, as the authors' wrapper does;
- the instruction: the first line of `goal` (the authors' `rollout` keeps
  `lang_annotation.split('\n')[0]`; `first_line=False` passes it whole); the runtime strips
  surrounding whitespace and truncates the prompt at 32 tokens, as the authors do.
- `tcp_rel=True`: the checkpoint predicts its relative action in the TCP frame (trained with the
  authors' `tcp_rel`; their evaluation switches it on when the checkpoint's name contains
  `tcp`), and the action is converted to the world frame before it is returned, as
  `ModelWrapper.step` does with `tcp_to_world_frame(action, robot_obs)` (`tcp_to_world_frame`
  below mirrors RoboUniView's `robouniview/utils.py`).

`step` returns what `env.step` expects: a numpy array of 7 values, the relative arm action (6)
and the gripper action +1 (open) / -1 (close). The authors' wrapper casts these to float16
(`action.cpu().detach().to(dtype=torch.float16).numpy()`); so does `RoboUniViewModel` by default
(`action_dtype=np.float16`). The authors' harness calls `model.step(obs, goal, env, get_action)`;
that form is accepted too.
"""

import os
from typing import TYPE_CHECKING, Any, Optional, Sequence, Tuple, Union

import numpy as np

from .._robouniview import Action, Camera, Policy

if TYPE_CHECKING:
    from ..client import PolicyClient

__all__ = [
    "RoboUniViewModel",
    "euler_xyz_to_matrix",
    "find_cameras",
    "first_line",
    "gripper_camera",
    "gripper_camera_view_matrix",
    "matrix_to_euler_xyz",
    "static_camera",
    "tcp_rel_from_checkpoint_name",
    "tcp_to_world_frame",
    "world_to_tcp_frame",
]


def first_line(instruction: Any) -> Any:
    """The first line of an instruction, as the authors' `rollout` keeps it
    (`lang_annotation.split('\\n')[0]`). (Their next line, a replace of U+2019 whose result is
    discarded, changes nothing, so nothing else is done here either.)"""
    return instruction.split("\n")[0] if isinstance(instruction, str) else instruction


def tcp_rel_from_checkpoint_name(name: Union[str, "os.PathLike[str]"]) -> bool:
    """The authors' rule (`robouniview/eval/eval.py`): `tcp_rel` is on when the checkpoint's
    name contains `tcp`."""
    return "tcp" in os.fspath(name)


def euler_xyz_to_matrix(euler: Any) -> np.ndarray:
    """pytorch3d's `euler_angles_to_matrix(e, convention="XYZ")`: R = Rx(e0) @ Ry(e1) @ Rz(e2)
    (rotations about the moving axes x, then y, then z). `euler`: [..., 3]."""
    e = np.asarray(euler, np.float64)
    c, s = np.cos(e), np.sin(e)
    one, zero = np.ones_like(e[..., 0]), np.zeros_like(e[..., 0])

    def m(rows):
        return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)

    rx = m([[one, zero, zero], [zero, c[..., 0], -s[..., 0]], [zero, s[..., 0], c[..., 0]]])
    ry = m([[c[..., 1], zero, s[..., 1]], [zero, one, zero], [-s[..., 1], zero, c[..., 1]]])
    rz = m([[c[..., 2], -s[..., 2], zero], [s[..., 2], c[..., 2], zero], [zero, zero, one]])
    return rx @ ry @ rz


def matrix_to_euler_xyz(matrix: Any) -> np.ndarray:
    """pytorch3d's `matrix_to_euler_angles(R, convention="XYZ")`: (atan2(-R12, R22),
    asin(R02), atan2(-R01, R00)). R02 is clipped to [-1, 1] (where pytorch3d's asin would give
    NaN and the authors fall back to a quaternion round trip, which lands on the same angle)."""
    r = np.asarray(matrix, np.float64)
    return np.stack(
        [
            np.arctan2(-r[..., 1, 2], r[..., 2, 2]),
            np.arcsin(np.clip(r[..., 0, 2], -1.0, 1.0)),
            np.arctan2(-r[..., 0, 1], r[..., 0, 0]),
        ],
        axis=-1,
    )


def _wrap_pi(a: np.ndarray) -> np.ndarray:
    a = np.where(a < -np.pi, a + 2 * np.pi, a)
    return np.where(a > np.pi, a - 2 * np.pi, a)


def tcp_to_world_frame(action: Any, robot_obs: Any) -> np.ndarray:
    """A relative action in the TCP frame, in the world frame (RoboUniView's
    `robouniview/utils.py: tcp_to_world_frame`, for one action): with world_T_tcp the rotation of
    the TCP's euler angles `robot_obs[3:6]` (XYZ),
    - position: world_T_tcp @ action[:3];
    - orientation: the TCP's rotation after the (downscaled, x 0.01) relative rotation
      tcp_new_T_tcp_old = R(action[3:6] * 0.01) is world_T_tcp @ inv(tcp_new_T_tcp_old); its euler
      angles minus robot_obs[3:6], wrapped into [-pi, pi], upscaled x 100;
    - gripper: unchanged.
    Computed in float64 (the authors compute in float32); returns float32 [7]."""
    a = np.asarray(action, np.float64).reshape(-1)
    obs = np.asarray(robot_obs, np.float64).reshape(-1)
    if a.shape[0] != 7 or obs.shape[0] < 6:
        raise ValueError(f"tcp_to_world_frame: expected a 7-value action and a robot_obs of 15, got {a.shape[0]} and {obs.shape[0]}")
    world_T_tcp = euler_xyz_to_matrix(obs[3:6])
    pos_w = world_T_tcp @ a[:3]
    tcp_new_T_tcp_old = euler_xyz_to_matrix(a[3:6] * 0.01)
    world_T_tcp_new = world_T_tcp @ np.linalg.inv(tcp_new_T_tcp_old)
    orn_w = _wrap_pi(matrix_to_euler_xyz(world_T_tcp_new) - obs[3:6]) * 100.0
    return np.concatenate([pos_w, orn_w, a[6:7]]).astype(np.float32)


def world_to_tcp_frame(action: Any, robot_obs: Any) -> np.ndarray:
    """The inverse of `tcp_to_world_frame` (RoboUniView's `world_to_tcp_frame`, how `tcp_rel`
    training labels are made): position tcp_T_world @ action[:3]; orientation the euler angles of
    inv(R(robot_obs[3:6] + action[3:6] * 0.01)) @ R(robot_obs[3:6]), wrapped, x 100."""
    a = np.asarray(action, np.float64).reshape(-1)
    obs = np.asarray(robot_obs, np.float64).reshape(-1)
    if a.shape[0] != 7 or obs.shape[0] < 6:
        raise ValueError(f"world_to_tcp_frame: expected a 7-value action and a robot_obs of 15, got {a.shape[0]} and {obs.shape[0]}")
    world_T_tcp = euler_xyz_to_matrix(obs[3:6])
    pos_t = np.linalg.inv(world_T_tcp) @ a[:3]
    world_T_tcp_new = euler_xyz_to_matrix(obs[3:6] + a[3:6] * 0.01)
    orn_t = _wrap_pi(matrix_to_euler_xyz(np.linalg.inv(world_T_tcp_new) @ world_T_tcp)) * 100.0
    return np.concatenate([pos_t, orn_t, a[6:7]]).astype(np.float32)


def _pybullet(physics: Any) -> Any:
    if physics is not None:
        return physics
    try:
        import pybullet
    except ImportError as e:
        raise ImportError(
            "robouniview.calvin: the gripper camera's pose is read from PyBullet (calvin_env's "
            "simulator); install pybullet, or pass physics= an object with getLinkState, "
            "getMatrixFromQuaternion and computeViewMatrix"
        ) from e
    return pybullet


def gripper_camera_view_matrix(cam: Any, physics: Any = None) -> Sequence[float]:
    """The gripper camera's current OpenGL view matrix (16 values, PyBullet's order), from the
    pose of its link: the calls of calvin_env's `GripperCamera.render` and of the authors'
    `get_gripper_camera_view_matrix`. `cam` is calvin_env's `GripperCamera` (`robot_uid`,
    `gripper_cam_link`, `cid`); `physics` is the pybullet module (imported when None)."""
    p = _pybullet(physics)
    camera_ls = p.getLinkState(bodyUniqueId=cam.robot_uid, linkIndex=cam.gripper_cam_link, physicsClientId=cam.cid)
    camera_pos, camera_orn = camera_ls[:2]
    cam_rot = np.array(p.getMatrixFromQuaternion(camera_orn)).reshape(3, 3)
    cam_rot_y, cam_rot_z = cam_rot[:, 1], cam_rot[:, 2]
    # camera: eye position, target position, up vector
    return p.computeViewMatrix(camera_pos, np.asarray(camera_pos) + cam_rot_y, -cam_rot_z)


def static_camera(cam: Any) -> Camera:
    """The calibration of calvin_env's `StaticCamera` (`viewMatrix`, `fov`, `width`, `height`)."""
    return Camera.from_calvin(cam.viewMatrix, cam.fov, cam.width, cam.height)


def gripper_camera(cam: Any, physics: Any = None) -> Camera:
    """The calibration of calvin_env's `GripperCamera` at the link's current pose."""
    return Camera.from_calvin(gripper_camera_view_matrix(cam, physics), cam.fov, cam.width, cam.height)


def find_cameras(env: Any) -> Tuple[Any, Any]:
    """(static, gripper) camera of a calvin_env environment: by `name` in `env.cameras`, else the
    first two, the order of CALVIN's camera configuration (what the authors' wrapper assumes)."""
    cameras = list(getattr(env, "cameras", None) or [])
    by_name = {getattr(c, "name", None): c for c in cameras}
    if "static" in by_name and "gripper" in by_name:
        return by_name["static"], by_name["gripper"]
    if len(cameras) >= 2:
        return cameras[0], cameras[1]
    raise ValueError(
        f"environment: expected a static and a gripper camera in env.cameras, found {len(cameras)} "
        f"({', '.join(str(n) for n in by_name) or 'none'})"
    )


def _is_policy_like(policy: Any) -> bool:
    """A policy object other than `Policy` (a `PolicyClient`): callable `step` and `reset`."""
    if isinstance(policy, (str, bytes, os.PathLike)):
        return False
    return callable(getattr(policy, "step", None)) and callable(getattr(policy, "reset", None))


def _rgb(obs: Any, key: str) -> np.ndarray:
    try:
        return obs["rgb_obs"][key]
    except (KeyError, TypeError, IndexError):
        raise ValueError(f"observation: obs['rgb_obs']['{key}'] is missing") from None


class RoboUniViewModel:
    """A model for CALVIN's evaluation harness (the `CalvinBaseModel` interface).

    RoboUniViewModel(policy, env=None, *, physics=None, action_dtype=np.float16, tcp_rel=False,
                     first_line=True, **policy_options)

    - policy: a `robouniview.Policy`, a `robouniview.client.PolicyClient` (the policy behind
      `robouniview serve`; any object with `step` and `reset` of `Policy`'s signature works), or
      the path of a weight file (then loaded with `policy_options`: tokenizer, backend, adapter,
      weights_f16).
    - env: the calvin_env environment whose cameras give the calibrations (or pass it to `step`).
    - physics: the pybullet module (imported when None), or a stand-in with `getLinkState`,
      `getMatrixFromQuaternion` and `computeViewMatrix`.
    - action_dtype: dtype of the returned action (the authors' wrapper returns float16).
    - tcp_rel: the checkpoint acts in the TCP frame; each action is converted to the world frame
      (`tcp_to_world_frame` with this step's `robot_obs`) as the authors' wrapper does: the
      action cast to `action_dtype` first, converted, cast again. `"auto"`: the authors' rule on
      the weight file's name (`tcp` in it; only when `policy` is a path).
    - first_line: pass only the instruction's first line (the authors' rollout does).

    After each step, `last_action` holds the runtime's `Action` (gripper probability, latency,
    warnings; a `RemoteAction` through a client).
    """

    def __init__(
        self,
        policy: Union[Policy, "PolicyClient", str, "os.PathLike[str]"],
        env: Any = None,
        *,
        physics: Any = None,
        action_dtype: Any = np.float16,
        tcp_rel: Union[bool, str] = False,
        first_line: bool = True,
        **policy_options: Any,
    ) -> None:
        if isinstance(policy, Policy) or _is_policy_like(policy):
            if policy_options:
                raise TypeError(f"RoboUniViewModel: options {sorted(policy_options)} apply only when policy is a path")
            if tcp_rel == "auto":
                raise ValueError("RoboUniViewModel: tcp_rel='auto' reads the weight file's name; pass policy as a path, or tcp_rel=True/False")
            self.policy = policy
        else:
            if tcp_rel == "auto":
                tcp_rel = tcp_rel_from_checkpoint_name(policy)
            self.policy = Policy(policy, **policy_options)
        if not isinstance(tcp_rel, bool):
            raise ValueError(f"RoboUniViewModel: tcp_rel must be True, False or 'auto', got {tcp_rel!r}")
        self.tcp_rel = tcp_rel
        self.first_line = bool(first_line)
        self.env = env
        self.physics = physics
        self.action_dtype = np.dtype(action_dtype)
        self.last_action: Optional[Action] = None

    def reset(self) -> None:
        """Start a subtask (the harness calls it before each instruction): clears the history."""
        self.policy.reset()

    def cameras(self, env: Any = None) -> Tuple[Camera, Camera]:
        """This step's (static, gripper) calibrations from the environment's cameras."""
        env = env if env is not None else self.env
        if env is None:
            raise ValueError(
                "environment: RoboUniViewModel needs the calvin_env environment for the camera "
                "calibrations; pass env= to RoboUniViewModel(...) or to step()"
            )
        static_cam, gripper_cam = find_cameras(env)
        return static_camera(static_cam), gripper_camera(gripper_cam, self.physics)

    def step(self, obs: Any, goal: str, env: Any = None, get_action: bool = True) -> np.ndarray:
        """One control step: `obs` as calvin_env's `get_obs()` returns it, `goal` the language
        instruction. Returns the 7-value action for `env.step` (arm 6, gripper +1 / -1).
        `env` and `get_action` are the extra arguments of the authors' harness; `get_action`
        is ignored (every step computes an action)."""
        calib_static, calib_gripper = self.cameras(env)
        try:
            robot_obs = obs["robot_obs"]
        except (KeyError, TypeError, IndexError):
            raise ValueError("observation: obs['robot_obs'] is missing") from None
        action = self.policy.step(
            _rgb(obs, "rgb_static"),
            _rgb(obs, "rgb_gripper"),
            calib_static,
            calib_gripper,
            robot_obs,
            first_line(goal) if self.first_line else goal,
        )
        self.last_action = action
        out = action.as_array().astype(self.action_dtype)
        if self.tcp_rel:
            out = tcp_to_world_frame(out.astype(np.float32), robot_obs).astype(self.action_dtype)
        return out
