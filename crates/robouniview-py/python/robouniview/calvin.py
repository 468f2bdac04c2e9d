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
- the instruction: `goal` as the harness passes it (the runtime strips surrounding whitespace
  and truncates the prompt at 32 tokens, as the authors do).

`step` returns what `env.step` expects: a numpy array of 7 values, the relative arm action (6)
and the gripper action +1 (open) / -1 (close). The authors' wrapper casts these to float16
(`action.cpu().detach().to(dtype=torch.float16).numpy()`); so does `RoboUniViewModel` by default
(`action_dtype=np.float16`). The authors' harness calls `model.step(obs, goal, env, get_action)`;
that form is accepted too.
"""

import os
from typing import Any, Optional, Sequence, Tuple, Union

import numpy as np

from ._robouniview import Action, Camera, Policy

__all__ = [
    "RoboUniViewModel",
    "find_cameras",
    "gripper_camera",
    "gripper_camera_view_matrix",
    "static_camera",
]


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


def _rgb(obs: Any, key: str) -> np.ndarray:
    try:
        return obs["rgb_obs"][key]
    except (KeyError, TypeError, IndexError):
        raise ValueError(f"observation: obs['rgb_obs']['{key}'] is missing") from None


class RoboUniViewModel:
    """A model for CALVIN's evaluation harness (the `CalvinBaseModel` interface).

    RoboUniViewModel(policy, env=None, *, physics=None, action_dtype=np.float16, **policy_options)

    - policy: a `robouniview.Policy`, or the path of a weight file (then loaded with
      `policy_options`: tokenizer, backend, adapter, weights_f16).
    - env: the calvin_env environment whose cameras give the calibrations (or pass it to `step`).
    - physics: the pybullet module (imported when None), or a stand-in with `getLinkState`,
      `getMatrixFromQuaternion` and `computeViewMatrix`.
    - action_dtype: dtype of the returned action (the authors' wrapper returns float16).

    After each step, `last_action` holds the runtime's `Action` (gripper probability, latency,
    warnings).
    """

    def __init__(
        self,
        policy: Union[Policy, str, "os.PathLike[str]"],
        env: Any = None,
        *,
        physics: Any = None,
        action_dtype: Any = np.float16,
        **policy_options: Any,
    ) -> None:
        if isinstance(policy, Policy):
            if policy_options:
                raise TypeError(f"RoboUniViewModel: options {sorted(policy_options)} apply only when policy is a path")
            self.policy = policy
        else:
            self.policy = Policy(policy, **policy_options)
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
            goal,
        )
        self.last_action = action
        return action.as_array().astype(self.action_dtype)
