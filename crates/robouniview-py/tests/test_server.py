"""`robouniview serve` (the binary, on 127.0.0.1 and a free port: conftest's session server,
with an API key) through `robouniview.client.PolicyClient`, `RoboUniViewModel` over a client, and
openpi's `WebsocketClientPolicy` (with its api_key): the episode fixture's actions as the
in-process `Policy` gives them (relative error <= 1e-5; bit-identical is expected, the same
kernels run on the same inputs). Every wait is bounded (server start 180 s, each reply 60 s)."""

import numpy as np
import pytest

from conftest import API_KEY, REL_TOL, recorded_steps, rel_err

pytest.importorskip("websockets", reason="robouniview.client needs websockets (the `client` extra)")
pytest.importorskip("msgpack", reason="robouniview.client needs msgpack (the `client` extra)")

from robouniview.calvin import RoboUniViewModel  # noqa: E402
from robouniview.client import PolicyClient, ServerError, camera_dict  # noqa: E402
from test_calvin import calvin_obs, env_for  # noqa: E402
from standin_calvin import link_pose_from_extrinsic  # noqa: E402

SERVER_TOL = 1e-5


def _replay_in_process(policy, steps):
    policy.reset()
    out = []
    for st in steps:
        if st.reset:
            policy.reset()
        a = policy.step(st.rgb_static, st.rgb_gripper, st.calib_static, st.calib_gripper, st.robot_obs, st.instruction)
        out.append((a.as_array(), a.gripper_prob))
    return out


def test_client_replays_the_episode_as_the_in_process_policy(server, policy, episode):
    steps = recorded_steps(episode)
    want = _replay_in_process(policy, steps)
    with PolicyClient(*server, api_key=API_KEY, timeout=60) as client:
        assert client.metadata["protocol"] == "robouniview-ws/1"
        assert client.metadata["robot_obs_len"] == 15
        worst = worst_fixture = 0.0
        for st, (w_action, w_prob) in zip(steps, want):
            if st.reset:
                client.reset()
            a = client.step(st.rgb_static, st.rgb_gripper, st.calib_static, st.calib_gripper, st.robot_obs, st.instruction)
            worst = max(worst, rel_err(a.as_array(), w_action), rel_err([a.gripper_prob], [w_prob]))
            worst_fixture = max(worst_fixture, rel_err(a.arm, st.expected_action[:6]))
            assert a.gripper == st.expected_action[6]
            assert a.server_timing["infer_ms"] > 0 and a.server_timing["batch_size"] >= 1
        print(f"\nepisode through the server: rel {worst:.2e} vs in-process, {worst_fixture:.2e} vs the fixture")
        assert worst <= SERVER_TOL and worst_fixture <= REL_TOL


def test_bad_input_names_the_field_and_the_connection_stays_up(server, episode):
    st = recorded_steps(episode)[0]
    with PolicyClient(*server, api_key=API_KEY, timeout=60) as client:
        with pytest.raises(ServerError, match="robot_obs") as e:
            client.step(st.rgb_static, st.rgb_gripper, st.calib_static, st.calib_gripper, np.zeros(3), st.instruction)
        assert e.value.field == "robot_obs"
        with pytest.raises(ServerError) as e:
            client.step(st.rgb_static[:, :, :2], st.rgb_gripper, st.calib_static, st.calib_gripper, st.robot_obs, st.instruction)
        assert e.value.field == "rgb_static"
        a = client.step(st.rgb_static, st.rgb_gripper, st.calib_static, st.calib_gripper, st.robot_obs, st.instruction)
        assert rel_err(a.arm, st.expected_action[:6]) <= REL_TOL


def test_calvin_model_through_a_client(server, episode):
    steps = recorded_steps(episode)
    env = env_for(steps)
    with PolicyClient(*server, api_key=API_KEY, timeout=60) as client:
        model = RoboUniViewModel(client, env, physics=env.physics, action_dtype=np.float32)
        model.reset()
        worst = 0.0
        for st in steps:
            if st.reset:
                model.reset()
            env.set_gripper_link_pose(*link_pose_from_extrinsic(st.calib_gripper.extrinsic))
            action = model.step(calvin_obs(st), st.instruction)
            assert action.shape == (7,) and action[6] == st.expected_action[6]
            worst = max(worst, rel_err(action[:6], st.expected_action[:6]))
        assert worst <= REL_TOL, worst


def test_openpi_websocket_client_talks_to_the_server(server, policy, episode):
    pytest.importorskip(
        "openpi_client.websocket_client_policy",
        reason="openpi-client is not installed (scripts/test-python.sh installs openpi-client==0.1.2 without its pins)",
    )
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    steps = recorded_steps(episode)[:3]
    want = _replay_in_process(policy, steps)
    client = WebsocketClientPolicy(host=server[0], port=server[1], api_key=API_KEY)
    try:
        assert client.get_server_metadata()["protocol"] == "robouniview-ws/1"
        for st, (w_action, _) in zip(steps, want):
            obs = {
                "rgb_static": st.rgb_static,
                "rgb_gripper": st.rgb_gripper,
                "calib_static": camera_dict(st.calib_static),
                "calib_gripper": camera_dict(st.calib_gripper),
                "robot_obs": st.robot_obs,
                "instruction": st.instruction,
                "reset": st.reset,
            }
            out = client.infer(obs)
            assert out["actions"].dtype == np.float32 and out["actions"].shape == (7,)
            assert rel_err(out["actions"], w_action) <= SERVER_TOL
            assert "infer_ms" in out["server_timing"]
        with pytest.raises(RuntimeError, match="instruction"):
            client.infer({**obs, "instruction": 3})
    finally:
        client._ws.close()
