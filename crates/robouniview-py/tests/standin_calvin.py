"""A stand-in for calvin_env's environment and PyBullet, replaying recorded calibrations (no
simulator in CI).

- `StandInStaticCamera`: calvin_env's `StaticCamera` attributes the model reads (`name`,
  `viewMatrix`, `fov`, `width`, `height`).
- `StandInGripperCamera`: calvin_env's `GripperCamera` attributes (`name`, `robot_uid`,
  `gripper_cam_link`, `cid`, `fov`, `width`, `height`).
- `StandInPhysics`: the three PyBullet calls the model makes, `getLinkState` (returning the
  recorded link pose), `getMatrixFromQuaternion` and `computeViewMatrix` (PyBullet's formulas;
  `test_calvin.py` checks them against PyBullet itself where it is installed).
- `link_pose_from_extrinsic`: the gripper camera link's pose that gives a recorded extrinsic
  through calvin_env's `computeViewMatrix(pos, pos + y_axis, -z_axis)`.
"""

import numpy as np


def view_matrix_from_extrinsic(E) -> tuple:
    """Inverse of `Camera.from_calvin`'s E: undo the OpenGL -> OpenCV row flip, transpose back to
    PyBullet's column-major 16 values. Exact (negations and a transpose)."""
    gl = np.array(E, np.float64).copy()
    gl[1:3] *= -1.0
    return tuple(gl.T.reshape(16))


def fov_from_intrinsic(K, height) -> float:
    return float(np.degrees(2.0 * np.arctan(height / (2.0 * K[0][0]))))


def quaternion_from_matrix(R) -> tuple:
    """(x, y, z, w) of a rotation matrix (Shepperd's method), PyBullet's quaternion order."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    return (float(x), float(y), float(z), float(w))


def link_pose_from_extrinsic(E):
    """(position, quaternion) of the gripper camera link. With the OpenCV camera axes as the rows
    r0 (right), r1 (down), r2 (forward) of E's rotation, `computeViewMatrix(pos, pos + y, -z)`
    looks along y with up -z, so the link axes are x = -r0, y = r2, z = r1; the position is the
    camera centre -R^T t."""
    E = np.asarray(E, np.float64)
    R, t = E[:3, :3], E[:3, 3]
    link = np.stack([-R[0], R[2], R[1]], axis=1)  # columns: the link's x, y, z axes in the world
    return tuple(-R.T @ t), quaternion_from_matrix(link)


class StandInPhysics:
    """PyBullet's `getLinkState`, `getMatrixFromQuaternion` and `computeViewMatrix`."""

    def __init__(self):
        self.links = {}
        self.calls = []

    def set_link_pose(self, body, link, position, orientation):
        self.links[(body, link)] = (tuple(position), tuple(orientation))

    def getLinkState(self, bodyUniqueId, linkIndex, computeLinkVelocity=0, computeForwardKinematics=0, physicsClientId=0):
        self.calls.append(("getLinkState", bodyUniqueId, linkIndex, physicsClientId))
        pos, orn = self.links[(bodyUniqueId, linkIndex)]
        # linkWorldPosition, linkWorldOrientation, localInertialFramePosition, ..., as PyBullet.
        return (pos, orn, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), pos, orn)

    @staticmethod
    def getMatrixFromQuaternion(quaternion, physicsClientId=0):
        """Row-major 3x3 as 9 floats."""
        x, y, z, w = quaternion
        return (
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        )  # fmt: skip

    @staticmethod
    def computeViewMatrix(cameraEyePosition, cameraTargetPosition, cameraUpVector, physicsClientId=0):
        """gluLookAt, column-major, float32 as PyBullet computes it."""
        eye, target, up = (np.asarray(v, np.float64) for v in (cameraEyePosition, cameraTargetPosition, cameraUpVector))
        f = target - eye
        f /= np.linalg.norm(f)
        s = np.cross(f, up / np.linalg.norm(up))
        s /= np.linalg.norm(s)
        u = np.cross(s, f)
        rows = np.array([[*s, -s @ eye], [*u, -u @ eye], [*-f, f @ eye], [0.0, 0.0, 0.0, 1.0]])
        return tuple(float(v) for v in rows.T.reshape(16).astype(np.float32))


class StandInStaticCamera:
    def __init__(self, view_matrix, fov, width, height):
        self.name = "static"
        self.viewMatrix = view_matrix
        self.fov, self.width, self.height = fov, width, height


class StandInGripperCamera:
    def __init__(self, fov, width, height, robot_uid=2, gripper_cam_link=11, cid=0):
        self.name = "gripper"
        self.robot_uid, self.gripper_cam_link, self.cid = robot_uid, gripper_cam_link, cid
        self.fov, self.width, self.height = fov, width, height


class StandInEnv:
    """`env.cameras` as calvin_env builds it (static, gripper); `set_gripper_link_pose` moves
    the gripper camera link to a recorded pose."""

    def __init__(self, static_cam, gripper_cam, physics):
        self.cameras = [static_cam, gripper_cam]
        self.physics = physics

    def set_gripper_link_pose(self, position, orientation):
        g = self.cameras[1]
        self.physics.set_link_pose(g.robot_uid, g.gripper_cam_link, position, orientation)


# --------------------------------------------------------------------------------------------
# A stand-in CALVIN environment and harness for `robouniview.calvin.evaluate` (calvin_env is not
# on PyPI). Deterministic and cheap; the interface is the harness's:
# - `StandInCalvinEnv`: calvin_env's `PlayTableSimEnv` as the harness uses it: `reset(robot_obs=,
#   scene_obs=)`, `get_obs()` ({"rgb_obs": {"rgb_static", "rgb_gripper"}, "robot_obs", ...}),
#   `get_info()`, `step(action) -> (obs, 0, False, info)`, `cameras` (static, gripper) and the
#   PyBullet calls of the gripper camera (`physics`). The TCP moves with the action's first
#   three values; the images shift with the TCP (so the policy's inputs follow its actions);
#   the gripper camera rides on the TCP. A fixed per-step cost (`step_cost_s`, slept) stands
#   for the simulator.
# - `StandInHarness`: the four harness pieces the evaluator takes: `sequences(n)` (chains of 5
#   distinct CALVIN task names from fixed initial states, in the form of `get_sequences`),
#   `initial_env_state` (calvin_agent's `get_env_state_for_initial_condition`'s robot_obs, offset
#   per initial state), `annotation` (a two-line instruction: the evaluator keeps the first),
#   and `task_oracle` (`StandInTasks`, the `get_task_info_for_set` of calvin_env's `Tasks`: here
#   a task succeeds once the TCP has moved 3 cm along its own axis and sign since the subtask's
#   start).
# - Faults, set by the initial state's "fault" key: "raise" makes env.step raise at its 3rd step;
#   "kill" makes the worker process exit there, once (a marker file says it happened); "hang"
#   makes it block there (a hung simulator) for `hang_s` (then raise: a bound should nothing
#   time it out), writing its process id to `hang_marker` first.
# --------------------------------------------------------------------------------------------

import os
import time
import zlib

# calvin_agent.evaluation.utils.get_env_state_for_initial_condition's robot_obs.
CALVIN_ROBOT_OBS = np.array(
    [0.02586889, -0.2313129, 0.5712808, 3.09045411, -0.02908596, 1.50013585, 0.07999963, -1.21779124,
     1.03987629, 2.11978254, -2.34205014, -0.87015899, 1.64119093, 0.55344928, 1.0]
)  # fmt: skip
# calvin_env conf/cameras/cameras/static.yaml.
STATIC_LOOK = (
    [2.871459009488717, -2.166602199425597, 2.555159848480571],
    [-0.026242351159453392, -0.0302329882979393, 0.3920000493526459],
    [0.4041403970338857, 0.22629790978217404, 0.8862616969685161],
)
STANDIN_TASKS = [
    "open_drawer", "close_drawer", "move_slider_left", "move_slider_right", "turn_on_lightbulb",
    "turn_off_lightbulb", "turn_on_led", "turn_off_led", "push_red_block_left", "push_blue_block_right",
    "lift_pink_block_table", "rotate_red_block_right",
]  # fmt: skip
MOVE_PER_STEP = 0.02  # metres per unit of action
SUCCESS_M = 0.03
FAULT_RAISE, FAULT_KILL, FAULT_HANG = 777.0, 666.0, 555.0

_IMAGES = {}


def _base_images():
    if not _IMAGES:
        rs = np.random.RandomState(1234)
        _IMAGES["static"] = rs.randint(0, 256, (200, 200, 3), dtype=np.uint8)
        _IMAGES["gripper"] = rs.randint(0, 256, (84, 84, 3), dtype=np.uint8)
    return _IMAGES["static"], _IMAGES["gripper"]


def task_rule(name):
    """(axis, sign) of a stand-in task: fixed by its name."""
    h = zlib.crc32(name.encode())
    return h % 3, (1.0 if (h >> 3) & 1 else -1.0)


class StandInTasks:
    """calvin_env's `Tasks.get_task_info_for_set`: the tasks of `task_filter` achieved between
    `start_info` and `end_info`."""

    def get_task_info_for_set(self, start_info, end_info, task_filter):
        start = np.asarray(start_info["robot_info"]["tcp_pos"])
        end = np.asarray(end_info["robot_info"]["tcp_pos"])
        done = set()
        for name in task_filter:
            axis, sign = task_rule(name)
            if (end[axis] - start[axis]) * sign > SUCCESS_M:
                done.add(name)
        return done


class StandInHarness:
    def __init__(self):
        self.task_oracle = StandInTasks()

    def sequences(self, num):
        rs = np.random.RandomState(0)
        out = []
        for i in range(num):
            state = {"led": i % 2, "lightbulb": (i // 2) % 2, "slider": ["right", "left"][(i // 4) % 2],
                     "drawer": "closed", "red_block": "table", "blue_block": "table",
                     "pink_block": "slider_left", "grasped": 0}  # fmt: skip
            out.append((state, tuple(rs.choice(STANDIN_TASKS, size=5, replace=False).tolist())))
        return out

    def initial_env_state(self, initial_state):
        rs = np.random.RandomState(zlib.crc32(str(initial_state.values()).encode()))
        robot_obs = CALVIN_ROBOT_OBS.copy()
        robot_obs[:3] += rs.uniform(-0.02, 0.02, 3)
        scene_obs = np.zeros(24)
        fault = initial_state.get("fault")
        if fault == "raise":
            scene_obs[0] = FAULT_RAISE
        elif fault == "kill":
            scene_obs[0] = FAULT_KILL
        elif fault == "hang":
            scene_obs[0] = FAULT_HANG
        return robot_obs, scene_obs

    def annotation(self, subtask):
        return subtask.replace("_", " ") + "\n(a second line, which the evaluator drops)"


class StandInCalvinEnv:
    def __init__(self, step_cost_s=0.0, kill_marker=None, hang_s=60.0, hang_marker=None):
        self.step_cost_s = step_cost_s
        self.kill_marker = kill_marker
        self.hang_s, self.hang_marker = hang_s, hang_marker
        self.physics = StandInPhysics()
        vm = StandInPhysics.computeViewMatrix(*STATIC_LOOK)
        self.cameras = [StandInStaticCamera(vm, 10.0, 200, 200), StandInGripperCamera(75.0, 84, 84)]
        import robouniview

        self._link_pos0, self._link_orn = link_pose_from_extrinsic(robouniview.Camera.example_gripper().extrinsic)
        self.robot_obs = CALVIN_ROBOT_OBS.copy()
        self.scene_obs = np.zeros(24)
        self.steps = 0

    def reset(self, robot_obs=None, scene_obs=None):
        self.robot_obs = np.array(robot_obs if robot_obs is not None else CALVIN_ROBOT_OBS, np.float64)
        self.scene_obs = np.array(scene_obs if scene_obs is not None else np.zeros(24), np.float64)
        self.steps = 0
        return self.get_obs()

    def _move_camera(self):
        g = self.cameras[1]
        pos = np.asarray(self._link_pos0) + (self.robot_obs[:3] - CALVIN_ROBOT_OBS[:3])
        self.physics.set_link_pose(g.robot_uid, g.gripper_cam_link, tuple(pos), self._link_orn)

    def get_obs(self):
        self._move_camera()
        static, gripper = _base_images()
        d = np.round((self.robot_obs[:3] - CALVIN_ROBOT_OBS[:3]) * 400).astype(int)
        rgba = np.empty((200, 200, 4), np.uint8)
        rgba[:, :, :3] = np.roll(static, (d[0], d[1]), axis=(0, 1))
        rgba[:, :, 3] = 255
        return {
            "rgb_obs": {"rgb_static": rgba[:, :, :3], "rgb_gripper": np.roll(gripper, d[2], axis=0)},
            "depth_obs": {},
            "robot_obs": self.robot_obs.copy(),
            "scene_obs": self.scene_obs.copy(),
        }

    def get_info(self):
        return {"robot_info": {"tcp_pos": tuple(self.robot_obs[:3]), "uid": 2}, "scene_info": {}}

    def step(self, action):
        a = np.asarray(action, np.float32).astype(np.float64)
        if a.shape != (7,):
            raise ValueError(f"stand-in env: expected a 7-value action, got shape {a.shape}")
        self.steps += 1
        if self.steps == 3 and self.scene_obs[0] == FAULT_RAISE:
            raise RuntimeError("stand-in env: simulated simulator failure")
        if self.steps == 3 and self.scene_obs[0] == FAULT_KILL and self.kill_marker and not os.path.exists(self.kill_marker):
            with open(self.kill_marker, "w") as f:
                f.write(str(os.getpid()))
            os._exit(17)
        if self.steps == 3 and self.scene_obs[0] == FAULT_HANG:
            if self.hang_marker:
                with open(self.hang_marker, "w") as f:
                    f.write(str(os.getpid()))
            time.sleep(self.hang_s)
            raise RuntimeError(f"stand-in env: the simulated hang ended after {self.hang_s} s (nothing timed it out)")
        if self.step_cost_s:
            time.sleep(self.step_cost_s)
        self.robot_obs[:3] += MOVE_PER_STEP * np.clip(a[:3], -1.0, 1.0)
        self.robot_obs[3:6] += 0.01 * np.clip(a[3:6], -1.0, 1.0)
        self.robot_obs[14] = 1.0 if a[6] > 0 else -1.0
        return self.get_obs(), 0, False, self.get_info()

    def close(self):
        pass


def make_standin_env(step_cost_s=0.0, kill_marker=None, hang_s=60.0, hang_marker=None):
    return StandInCalvinEnv(step_cost_s=step_cost_s, kill_marker=kill_marker, hang_s=hang_s, hang_marker=hang_marker)
