"""`robouniview.calvin.evaluate` with the stand-in environment and harness (standin_calvin.py):
per-chain results identical to a sequential run of the same chains with the same policy, with 1,
2 and 4 worker processes stepping one batched in-process policy; resuming from a results file cut
after a crash; a worker process that dies (its chain runs again on a new worker), an
environment that raises (that chain fails with the error, the others go on) and one that hangs
(its worker is killed after chain_timeout_s, that chain fails with a timeout error, the others go
on). Also the harness details: tcp_rel against a hand-computed rotation, the first line of an
instruction, the table.

Short episodes (EP_LEN 5) and few chains: the point is the machinery, not the policy."""

import functools
import json
import os
import time
import zlib

import numpy as np
import pytest

import robouniview
from robouniview.calvin import (
    RoboUniViewModel,
    euler_xyz_to_matrix,
    first_line,
    tcp_rel_from_checkpoint_name,
    tcp_to_world_frame,
    world_to_tcp_frame,
)
from robouniview.calvin.evaluate import (
    Summary,
    chain_outcome,
    count_success,
    evaluate,
    format_table,
    load_results,
    run_chain,
)
from conftest import WEIGHTS
from standin_calvin import StandInCalvinEnv, StandInHarness, make_standin_env

EP_LEN = 5
CHAINS = 4


@pytest.fixture(scope="module")
def policy4():
    """Four robot slots, stepped one after another (max_batch 1): each robot bit-identical to
    stepping alone, so the chains' results must be identical whatever the worker count."""
    return robouniview.Policy(WEIGHTS, max_robots=4, max_batch=1)


def sequential(policy, sequences, env_factory=make_standin_env):
    """The reference: the chains one after another in this process, robot 0, no evaluator
    machinery beyond `run_chain` (the harness's evaluate_sequence)."""
    harness = StandInHarness()
    env = env_factory()
    model = RoboUniViewModel(policy, env, physics=env.physics)
    out = []
    for i, (state, seq) in enumerate(sequences):
        r = run_chain(env, model, harness, {"chain": i, "initial_state": dict(state), "sequence": list(seq)}, ep_len=EP_LEN)
        out.append(r)
        if "error" in r:
            env = env_factory()
            model = RoboUniViewModel(policy, env, physics=env.physics)
    return out


@pytest.fixture(scope="module")
def reference(policy4):
    seqs = StandInHarness().sequences(CHAINS)
    return seqs, sequential(policy4, seqs)


def outcomes(results):
    return [chain_outcome(r) for r in sorted(results, key=lambda r: r["chain"])]


def test_reference_is_a_meaningful_mix(reference):
    """The stand-in's chains end at different lengths (successes and failures), so identical
    results across runs say something."""
    _, ref = reference
    lengths = [r["length"] for r in ref]
    steps = sum(s["steps"] for r in ref for s in r["subtasks"])
    print(f"\nreference chains: lengths {lengths}, {steps} steps")
    assert all("error" not in r for r in ref)
    assert any(s["success"] for r in ref for s in r["subtasks"]), "no subtask ever succeeds"
    assert any(not s["success"] for r in ref for s in r["subtasks"]), "every subtask succeeds"


@pytest.mark.parametrize("workers", [1, 2, 4])
def test_workers_give_the_sequential_results(policy4, reference, workers, tmp_path):
    seqs, ref = reference
    out = tmp_path / "results.jsonl"
    summary = evaluate(
        policy=policy4, env_factory=make_standin_env, harness_factory=StandInHarness, sequences=seqs,
        ep_len=EP_LEN, workers=workers, out=out, progress=False,
    )  # fmt: skip
    assert outcomes(summary.results) == outcomes(ref)
    assert summary.ran == CHAINS and not summary.errors
    # The file: one line per chain with the harness's fields; the table from the same numbers.
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert sorted(r["chain"] for r in lines) == list(range(CHAINS))
    assert outcomes(lines) == outcomes(ref)
    for r in lines:
        assert set(r) >= {"chain", "initial_state", "sequence", "subtasks", "length", "seed", "timing"}
        assert r["length"] == sum(s["success"] for s in r["subtasks"])
        t = r["timing"]
        assert t["steps"] == sum(s["steps"] for s in r["subtasks"]) and t["policy_s"] > 0 and t["env_s"] >= 0
    lengths = [r["length"] for r in ref]
    assert summary.success_rates == count_success(lengths)
    assert summary.avg_len == pytest.approx(np.mean(lengths))
    assert f"{summary.avg_len:.2f}" in summary.table()


def test_resume_after_a_crash(policy4, reference, tmp_path):
    """A results file cut by a crash (two whole lines and a torn third): the rerun runs only the
    missing chains and ends with the sequential results."""
    seqs, ref = reference
    out = tmp_path / "results.jsonl"
    whole = [json.dumps(r) for r in ref[:2]]
    out.write_text("\n".join(whole) + "\n" + json.dumps(ref[2])[:40])
    assert sorted(load_results(out)) == [0, 1]
    summary = evaluate(
        policy=policy4, env_factory=make_standin_env, harness_factory=StandInHarness, sequences=seqs,
        ep_len=EP_LEN, workers=2, out=out, progress=False,
    )  # fmt: skip
    assert summary.ran == CHAINS - 2
    assert outcomes(summary.results) == outcomes(ref)
    lines = [json.loads(line) for line in out.read_text().splitlines()]  # the torn line is gone
    assert sorted(r["chain"] for r in lines) == list(range(CHAINS))
    # A file of another evaluation is refused, not mixed in.
    other = [(s, tuple(reversed(q))) for s, q in seqs]
    with pytest.raises(ValueError, match="another evaluation"):
        evaluate(policy=policy4, env_factory=make_standin_env, harness_factory=StandInHarness, sequences=other,
                 ep_len=EP_LEN, workers=1, out=out, progress=False)  # fmt: skip


def test_a_killed_worker_and_a_raising_environment(policy4, tmp_path):
    """Chain 1's worker process dies at its third step (once: its chain runs again on a new
    worker); chain 2's environment raises at its third step (that chain fails with the error, the
    worker gets a fresh environment, the others go on). Everything else as the sequential run."""
    seqs = StandInHarness().sequences(CHAINS)
    seqs[1][0]["fault"] = "kill"
    seqs[2][0]["fault"] = "raise"
    ref = sequential(policy4, seqs)  # no marker: the stand-in does not kill in the reference
    assert "error" in ref[2] and "error" not in ref[1]
    marker = tmp_path / "killed"
    summary = evaluate(
        policy=policy4, env_factory=functools.partial(make_standin_env, kill_marker=str(marker)),
        harness_factory=StandInHarness, sequences=seqs, ep_len=EP_LEN, workers=2,
        out=tmp_path / "results.jsonl", progress=False,
    )  # fmt: skip
    assert marker.exists(), "the worker was never killed"
    assert outcomes(summary.results) == outcomes(ref)
    (err,) = summary.errors
    assert err["chain"] == 2 and "simulated simulator failure" in err["error"]
    assert err["subtasks"][-1]["success"] is False and "simulated" in err["subtasks"][-1]["error"]
    assert "1 chain(s) ended in an error" in summary.table()


class InstantAction:
    def __init__(self, values):
        self._values = values
        self.gripper_prob, self.latency_ms, self.warnings = 0.9, 0.0, []

    def as_array(self):
        return self._values.copy()


class InstantPolicy:
    """A policy-like object for the evaluator's pipe mode (`step_batch`, `reset_robot`) and for
    RoboUniViewModel (`step`, `reset`), answering at once with an action fixed by the
    instruction: the machinery without the GPU's step time."""

    max_robots = max_batch = 4

    def _action(self, instruction):
        h = zlib.crc32(instruction.encode())
        return InstantAction(np.array([0.9 if (h >> k) & 1 else -0.9 for k in range(3)] + [0.0, 0.0, 0.0, 1.0], np.float32))

    def step(self, rgb_static, rgb_gripper, calib_static, calib_gripper, robot_obs, instruction):
        return self._action(instruction)

    def reset(self):
        pass

    def step_batch(self, requests):
        return [self._action(r[6]) for r in requests]

    def reset_robot(self, robot):
        pass


def test_a_hung_environment_times_out(tmp_path):
    """Chain 0's environment blocks at its third step (a hung simulator: its process alive, no
    answer): after chain_timeout_s the evaluator kills that worker process, writes the chain as
    failed with a timeout error (not run again), and the other chains run on the other worker and
    the replacement with the sequential results. The instant policy keeps a chain to
    milliseconds, so a 4 s limit is far above any chain's time and the test takes seconds; the
    hang itself would end (and fail the test) after 60 s."""
    policy = InstantPolicy()
    clean = StandInHarness().sequences(CHAINS)
    ref = sequential(policy, clean)
    assert all("error" not in r for r in ref)
    seqs = [(dict(clean[0][0], fault="hang"), clean[0][1])] + clean[1:]
    marker = tmp_path / "hung"
    t0 = time.monotonic()
    summary = evaluate(
        policy=policy, env_factory=functools.partial(make_standin_env, hang_s=60.0, hang_marker=str(marker)),
        harness_factory=StandInHarness, sequences=seqs, ep_len=EP_LEN, workers=2, out=tmp_path / "results.jsonl",
        progress=False, chain_timeout_s=4.0,
    )  # fmt: skip
    wall = time.monotonic() - t0
    assert marker.exists(), "the environment never hung"
    assert summary.ran == CHAINS
    assert outcomes(summary.results)[1:] == outcomes(ref)[1:]
    (err,) = summary.errors
    assert err["chain"] == 0 and err["length"] == 0 and err["subtasks"] == []
    assert "timed out" in err["error"] and "4 s (chain_timeout_s)" in err["error"], err["error"]
    assert 4.0 <= wall < 60.0, wall
    # The hung process was killed (and reaped), not left behind.
    with pytest.raises(ProcessLookupError):
        os.kill(int(marker.read_text()), 0)
    lines = [json.loads(line) for line in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert sorted(r["chain"] for r in lines) == list(range(CHAINS))


# --- the harness's details -------------------------------------------------------------------


def test_tcp_to_world_frame_against_hand_computed_rotations():
    # TCP rotated 90 degrees about z: its x axis is the world's y. A relative rotation about the
    # TCP's z of 0.5 (x 0.01 -> 0.005 rad) gives world_T_tcp_new = Rz(pi/2) Rz(-0.005): -0.005 rad
    # about z, x 100 -> -0.5. (The authors' convention: tcp_new_T_tcp_old.)
    obs = np.zeros(15)
    obs[3:6] = [0.0, 0.0, np.pi / 2]
    got = tcp_to_world_frame([1.0, 0.0, 0.0, 0.0, 0.0, 0.5, 1.0], obs)
    np.testing.assert_allclose(got, [0.0, 1.0, 0.0, 0.0, 0.0, -0.5, 1.0], atol=1e-6)
    # TCP pointing down (x rotated by pi, as CALVIN's robot about is): y and z flip.
    obs[3:6] = [np.pi, 0.0, 0.0]
    got = tcp_to_world_frame([0.1, 0.2, 0.3, 0.3, 0.0, 0.0, -1.0], obs)
    np.testing.assert_allclose(got, [0.1, -0.2, -0.3, -0.3, 0.0, 0.0, -1.0], atol=1e-5)
    # CALVIN's start pose (euler 3.09, -0.03, 1.50): the position by the rotation written out,
    # R = Rx(a) Ry(b) Rz(c), and world_to_tcp_frame undoing it.
    a, b, c = 3.09045411, -0.02908596, 1.50013585
    obs[3:6] = [a, b, c]
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    R = np.array([
        [cb * cc, -cb * sc, sb],
        [sa * sb * cc + ca * sc, -sa * sb * sc + ca * cc, -sa * cb],
        [-ca * sb * cc + sa * sc, ca * sb * sc + sa * cc, ca * cb],
    ])  # fmt: skip
    np.testing.assert_allclose(euler_xyz_to_matrix([a, b, c]), R, atol=1e-12)
    act = np.array([0.4, -0.7, 0.2, 0.5, -0.3, 0.8, 1.0])
    got = tcp_to_world_frame(act, obs)
    np.testing.assert_allclose(got[:3], R @ act[:3], atol=1e-6)
    np.testing.assert_allclose(world_to_tcp_frame(got, obs), act, atol=1e-4)
    assert got[6] == 1.0 and got.dtype == np.float32
    with pytest.raises(ValueError, match="7-value action"):
        tcp_to_world_frame([0.0] * 6, obs)


class RecordingPolicy:
    """A policy-like object (step, reset) answering a fixed action, recording the instructions."""

    def __init__(self, action):
        self.action = np.asarray(action, np.float32)
        self.instructions = []

    def step(self, rgb_static, rgb_gripper, calib_static, calib_gripper, robot_obs, instruction):
        self.instructions.append(instruction)
        values = self.action

        class A:
            gripper_prob = 0.9
            warnings = []

            @staticmethod
            def as_array():
                return values.copy()

        return A()

    def reset(self):
        pass


def test_model_converts_tcp_actions_and_keeps_the_first_line():
    env = StandInCalvinEnv()
    obs = env.reset(robot_obs=np.r_[0.0, 0.0, 0.5, np.pi, 0.0, np.pi / 2, np.zeros(9)])
    fake = RecordingPolicy([0.1, 0.2, 0.3, 0.0, 0.0, 0.5, 1.0])
    world = RoboUniViewModel(fake, env, physics=env.physics)
    tcp = RoboUniViewModel(fake, env, physics=env.physics, tcp_rel=True)
    assert np.array_equal(world.step(obs, "open the drawer\nsecond line"), fake.action.astype(np.float16))
    got = tcp.step(obs, "open the drawer")
    want = tcp_to_world_frame(fake.action.astype(np.float16).astype(np.float32), obs["robot_obs"]).astype(np.float16)
    assert got.dtype == np.float16 and np.array_equal(got, want)
    # Rx(pi) Rz(pi/2): TCP x -> world y... position (0.1, 0.2, 0.3) -> (-0.2, -0.1, -0.3).
    np.testing.assert_allclose(got[:3].astype(np.float32), [-0.2, -0.1, -0.3], atol=2e-3)
    assert fake.instructions == ["open the drawer", "open the drawer"]
    whole = RoboUniViewModel(fake, env, physics=env.physics, first_line=False)
    whole.step(obs, "a\nb")
    assert fake.instructions[-1] == "a\nb"
    assert first_line("push the block\nthen more") == "push the block" and first_line("x") == "x"
    assert tcp_rel_from_checkpoint_name("ckpt/robouniview_tcp_rel_4.safetensors")
    assert not tcp_rel_from_checkpoint_name("weights/robouniview.safetensors")
    with pytest.raises(ValueError, match="tcp_rel='auto'"):
        RoboUniViewModel(fake, env, tcp_rel="auto")


def test_table_is_the_harness_count():
    s = Summary(results=[], success_rates=count_success([0, 1, 5, 3]), avg_len=2.25)
    assert s.success_rates == [0.75, 0.5, 0.5, 0.25, 0.25]
    assert "| 75.0% | 50.0% | 50.0% | 25.0% | 25.0% | 2.25 |" in format_table(s)


def test_evaluate_refuses_bad_arguments(policy4):
    with pytest.raises(ValueError, match="env_factory"):
        evaluate(policy=policy4, sequences=[])
    with pytest.raises(ValueError, match="exactly one of"):
        evaluate(policy=policy4, server=("127.0.0.1", 1), env_factory=make_standin_env, sequences=[])
    with pytest.raises(ValueError, match="robot slots"):
        evaluate(policy=policy4, env_factory=make_standin_env, harness_factory=StandInHarness,
                 sequences=StandInHarness().sequences(1), workers=5, progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="chain_timeout_s"):
        evaluate(policy=policy4, env_factory=make_standin_env, sequences=[], chain_timeout_s=-1)
