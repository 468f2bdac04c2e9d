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
