"""`robouniview.calvin.RoboUniViewModel` in CALVIN's evaluation loop, with a stand-in environment
that replays the episode fixture's calibrations (no simulator): the static camera from its
`viewMatrix` and fov, the gripper camera recomputed every step from its link's pose with the
PyBullet calls of calvin_env and the authors' wrapper. Where PyBullet is installed, the stand-in's
PyBullet formulas and the gripper camera's axes are checked against PyBullet itself."""

import numpy as np
import pytest

import robouniview
from robouniview.calvin import RoboUniViewModel, find_cameras, gripper_camera, static_camera
from conftest import REL_TOL, recorded_steps, rel_err
from standin_calvin import (
    StandInEnv,
    StandInGripperCamera,
    StandInPhysics,
    StandInStaticCamera,
    fov_from_intrinsic,
    link_pose_from_extrinsic,
    view_matrix_from_extrinsic,
)

# calvin_env conf/cameras/static.yaml (the static camera of the benchmark's scenes).
CALVIN_STATIC = dict(
    look_from=[2.871459009488717, -2.166602199425597, 2.555159848480571],
    look_at=[-0.026242351159453392, -0.0302329882979393, 0.3920000493526459],
    up_vector=[0.4041403970338857, 0.22629790978217404, 0.8862616969685161],
)


def env_for(steps):
    """A stand-in env with the fixture's static camera (fov 10) and a gripper camera (fov 75)."""
    st0 = steps[0]
    h = st0.rgb_static.shape[0]
    static = StandInStaticCamera(view_matrix_from_extrinsic(st0.calib_static.extrinsic), 10.0, h, h)
    # The fixture's intrinsics are CALVIN's: f = H / (2 tan(fov / 2)) with fov 10 and 75.
    assert abs(fov_from_intrinsic(st0.calib_static.intrinsic, 200) - 10.0) < 1e-9
    assert abs(fov_from_intrinsic(st0.calib_gripper.intrinsic, 84) - 75.0) < 1e-9
    gripper = StandInGripperCamera(75.0, 84, 84)
    return StandInEnv(static, gripper, StandInPhysics())


def calvin_obs(st):
    """The observation as calvin_env's get_obs() gives it: RGB views of RGBA buffers (strided),
    robot_obs in float64."""
    def rgba_view(rgb):
        buf = np.full(rgb.shape[:2] + (4,), 255, np.uint8)
        buf[:, :, :3] = rgb
        return buf[:, :, :3]

    return {
        "rgb_obs": {"rgb_static": rgba_view(st.rgb_static), "rgb_gripper": rgba_view(st.rgb_gripper)},
        "robot_obs": st.robot_obs.astype(np.float64),
    }


def test_episode_fixture_through_the_calvin_model(policy, episode):
    steps = recorded_steps(episode)
    env = env_for(steps)
    model = RoboUniViewModel(policy, env, physics=env.physics, action_dtype=np.float32)
    policy.reset()
    worst_arm = worst_prob = worst_calib = 0.0
    mismatches = 0
    for st in steps:
        if st.reset:
            model.reset()  # the harness resets at the start of each subtask
        env.set_gripper_link_pose(*link_pose_from_extrinsic(st.calib_gripper.extrinsic))
        cs, cg = model.cameras()
        assert np.array_equal(cs.extrinsic, st.calib_static.extrinsic)
        assert np.allclose(cs.intrinsic, st.calib_static.intrinsic, rtol=1e-13, atol=0)
        assert np.allclose(cg.intrinsic, st.calib_gripper.intrinsic, rtol=1e-13, atol=0)
        worst_calib = max(worst_calib, float(np.max(np.abs(cg.extrinsic - st.calib_gripper.extrinsic))))
        action = model.step(calvin_obs(st), st.instruction)
        assert action.shape == (7,) and action.dtype == np.float32
        worst_arm = max(worst_arm, rel_err(action[:6], st.expected_action[:6]))
        worst_prob = max(worst_prob, rel_err([model.last_action.gripper_prob], [st.expected_gripper_prob]))
        mismatches += int(action[6] != st.expected_action[6])
    print(
        f"\nepisode_tiny through RoboUniViewModel: gripper extrinsic from the link pose max abs "
        f"{worst_calib:.2e}, action.arm rel {worst_arm:.3e}, gripper_prob rel {worst_prob:.3e}, "
        f"gripper mismatches {mismatches}"
    )
    # The link pose goes through PyBullet's float32 view matrix: a few float32 roundings.
    assert worst_calib < 1e-6
    assert mismatches == 0
    assert worst_arm <= REL_TOL and worst_prob <= REL_TOL, (worst_arm, worst_prob)
    # The gripper calibration was read from the link at every step, with the authors' arguments.
    link_calls = [c for c in env.physics.calls if c[0] == "getLinkState"]
    assert len(link_calls) >= len(steps) and set(link_calls) == {("getLinkState", 2, 11, 0)}


def test_default_action_is_float16_as_the_authors_return_it(policy, episode):
    steps = recorded_steps(episode)
    env = env_for(steps)
    model = RoboUniViewModel(policy, physics=env.physics)
    model.reset()
    st = steps[0]
    env.set_gripper_link_pose(*link_pose_from_extrinsic(st.calib_gripper.extrinsic))
    action = model.step(calvin_obs(st), st.instruction, env, True)  # the authors' harness form
    assert action.dtype == np.float16 and action.shape == (7,)
    want = st.expected_action.astype(np.float16)
    assert action[6] == want[6] and action[6] in (-1.0, 1.0)
    assert np.all(np.abs(action[:6].astype(np.float32) - want[:6].astype(np.float32)) <= np.spacing(np.abs(want[:6])))


def test_calvin_static_camera_from_its_configuration():
    """The static camera of calvin_env's configuration, through its viewMatrix, is the runtime's
    CALVIN static camera."""
    vm = StandInPhysics.computeViewMatrix(CALVIN_STATIC["look_from"], CALVIN_STATIC["look_at"], CALVIN_STATIC["up_vector"])
    cam = static_camera(StandInStaticCamera(vm, 10, 200, 200))
    want = robouniview.Camera.calvin_static()
    assert np.allclose(cam.extrinsic, want.extrinsic, atol=1e-6) and np.array_equal(cam.intrinsic, want.intrinsic)
    cam.validate("static")


def test_cameras_are_found_by_name_then_by_order():
    s, g = StandInStaticCamera(tuple(range(16)), 10, 200, 200), StandInGripperCamera(75, 84, 84)

    class Env:
        cameras = [g, s]

    assert find_cameras(Env()) == (s, g)
    s.name, g.name = "front", "wrist"
    Env.cameras = [s, g]
    assert find_cameras(Env()) == (s, g)
    Env.cameras = [s]
    with pytest.raises(ValueError, match="expected a static and a gripper camera"):
        find_cameras(Env())


def test_calvin_model_errors_name_what_is_missing(policy):
    with pytest.raises(ValueError, match="environment"):
        RoboUniViewModel(policy).step({}, "open the drawer")
    steps_env = StandInEnv(StandInStaticCamera((0.0,) * 16, 10, 200, 200), StandInGripperCamera(75, 84, 84), StandInPhysics())
    steps_env.set_gripper_link_pose((0.0, 0.0, 0.5), (1.0, 0.0, 0.0, 0.0))
    model = RoboUniViewModel(policy, steps_env, physics=steps_env.physics)
    with pytest.raises(ValueError, match="robot_obs"):
        model.step({"rgb_obs": {}}, "open the drawer")
    with pytest.raises(ValueError, match="rgb_static"):
        model.step({"rgb_obs": {}, "robot_obs": np.zeros(15)}, "open the drawer")
    with pytest.raises(TypeError, match="only when policy is a path"):
        RoboUniViewModel(policy, weights_f16=True)


def test_standin_physics_and_gripper_axes_against_pybullet(episode):
    """PyBullet itself (where it installs): the stand-in's getMatrixFromQuaternion and
    computeViewMatrix agree with it on the recorded poses, and for a real robot link the gripper
    camera looks along the link's y axis with its image 'down' along the link's z axis, centred
    on the link."""
    p = pytest.importorskip("pybullet")
    pybullet_data = pytest.importorskip("pybullet_data")
    for st in recorded_steps(episode):
        pos, orn = link_pose_from_extrinsic(st.calib_gripper.extrinsic)
        assert np.allclose(p.getMatrixFromQuaternion(orn), StandInPhysics.getMatrixFromQuaternion(orn), atol=1e-6)
        R = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        args = (pos, np.asarray(pos) + R[:, 1], -R[:, 2])
        assert np.allclose(p.computeViewMatrix(*args), StandInPhysics.computeViewMatrix(*args), atol=2e-6)

    cid = p.connect(p.DIRECT)
    try:
        p.setAdditionalSearchPath(pybullet_data.getDataPath())
        robot = p.loadURDF("kuka_iiwa/model.urdf", useFixedBase=True, physicsClientId=cid)
        link = p.getNumJoints(robot, physicsClientId=cid) - 1
        for j, q in enumerate([0.3, -0.5, 0.2, 1.1, -0.4, 0.7, 0.1]):
            p.resetJointState(robot, j, q, physicsClientId=cid)
        cam = StandInGripperCamera(75.0, 84, 84, robot_uid=robot, gripper_cam_link=link, cid=cid)
        E = gripper_camera(cam, p).extrinsic
        pos, orn = p.getLinkState(robot, link, physicsClientId=cid)[:2]
        R = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        assert np.allclose(E[2, :3], R[:, 1], atol=1e-6)  # forward = link y
        assert np.allclose(E[1, :3], R[:, 2], atol=1e-6)  # image down = link z
        assert np.allclose(E[0, :3], -R[:, 0], atol=1e-6)  # image right = -link x
        assert np.allclose(E[:3, :3] @ np.asarray(pos) + E[:3, 3], 0.0, atol=1e-5)  # centred on the link
    finally:
        p.disconnect(cid)
