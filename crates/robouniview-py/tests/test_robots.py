"""Several robots on one Policy (`max_robots`, `max_batch`): the committed episode fixture replayed
by three robots at once, interleaved and offset, gives each robot the actions it gets alone:
bit-identical with max_batch=1 (the same kernels on the same inputs, one robot at a time), and
within 1e-5 relative with max_batch=3 (one submission per round; matmuls over more rows may sum
in another order), gripper decisions identical, as the Rust tests of `step_batch`. One robot's bad
input in a batch is that entry's exception only and leaves its history as it was."""

import numpy as np
import pytest

import robouniview
from conftest import WEIGHTS, recorded_steps, rel_err, synthetic_inputs

# The Rust tests' tolerance of a batched step against the robot's step alone.
BATCH_REL_TOL = 1e-5
# Robot 2 starts 7 steps after robots 0 and 1, so the robots' histories differ in length.
OFFSETS = [0, 0, 7]


def args(st):
    return (st.rgb_static, st.rgb_gripper, st.calib_static, st.calib_gripper, st.robot_obs, st.instruction)


def as_dict(robot, st):
    keys = ("rgb_static", "rgb_gripper", "calib_static", "calib_gripper", "robot_obs", "instruction")
    return dict(robot=robot, **dict(zip(keys, args(st))))


@pytest.fixture(scope="module")
def steps(episode):
    return recorded_steps(episode)


@pytest.fixture(scope="module")
def alone(policy, steps):
    """The episode through `step` on a one-robot policy: (as_array, gripper_prob) per step."""
    policy.reset()
    out = []
    for st in steps:
        if st.reset:
            policy.reset()
        a = policy.step(*args(st))
        out.append((a.as_array(), a.gripper_prob))
    return out


def replay_robots(p, steps, use_step_robot):
    """Three robots, one step_batch per round in an order that changes each round; with
    `use_step_robot`, robot 1 steps on its own (step_robot) every third round."""
    for r in range(3):
        p.reset_robot(r)
    got = [[] for _ in range(3)]
    for rnd in range(len(steps) + OFFSETS[2]):
        order = [0, 1, 2] if rnd % 2 == 0 else [2, 0, 1]
        batch, robots = [], []
        for r in order:
            s = rnd - OFFSETS[r]
            if not 0 <= s < len(steps):
                continue
            st = steps[s]
            if st.reset:
                p.reset_robot(r)
            if use_step_robot and r == 1 and rnd % 3 == 0:
                a = p.step_robot(1, *args(st))
                got[1].append((a.as_array(), a.gripper_prob))
                continue
            # Tuples and dicts both.
            batch.append((r, *args(st)) if r != 2 else as_dict(r, st))
            robots.append(r)
        for r, a in zip(robots, p.step_batch(batch)):
            assert isinstance(a, robouniview.Action), (r, a)
            got[r].append((a.as_array(), a.gripper_prob))
    return got


def test_properties_and_defaults(policy):
    assert (policy.max_robots, policy.max_batch) == (1, 1)
    p = robouniview.Policy(WEIGHTS, max_robots=2, max_batch=8)
    assert (p.max_robots, p.max_batch) == (2, 2)  # max_batch is clamped to the robot slots
    with pytest.raises(ValueError, match="max_robots"):
        robouniview.Policy(WEIGHTS, max_robots=5000)


def test_interleaved_robots_bit_identical_to_alone(steps, alone):
    p = robouniview.Policy(WEIGHTS, max_robots=3)
    assert (p.max_robots, p.max_batch) == (3, 1)
    got = replay_robots(p, steps, use_step_robot=True)
    for r in range(3):
        assert len(got[r]) == len(steps)
        for s, ((arm, prob), (want_arm, want_prob)) in enumerate(zip(got[r], alone)):
            assert np.array_equal(arm, want_arm), (r, s, arm, want_arm)
            assert prob == want_prob, (r, s)
    # The second subtask has steps 15-19: 5 steps since the reset, robot 0's count is steps_since_reset.
    assert [p.robot_steps(r) for r in range(3)] == [5, 5, 5]
    assert p.steps_since_reset == 5


def test_batched_robots_agree_with_alone(steps, alone):
    p = robouniview.Policy(WEIGHTS, max_robots=3, max_batch=3)
    assert (p.max_robots, p.max_batch) == (3, 3)
    got = replay_robots(p, steps, use_step_robot=False)
    worst = 0.0
    for r in range(3):
        assert len(got[r]) == len(steps)
        for s, ((arm, prob), (want_arm, want_prob)) in enumerate(zip(got[r], alone)):
            assert arm[6] == want_arm[6], (r, s)  # the gripper decision
            worst = max(worst, rel_err(arm[:6], want_arm[:6]), rel_err([prob], [want_prob]))
    print(f"\nthree robots batched (max_batch=3) vs alone: worst rel error {worst:.3e} (tolerance {BATCH_REL_TOL:.0e})")
    assert worst <= BATCH_REL_TOL, worst


@pytest.mark.parametrize("max_batch", [1, 3])
def test_bad_robot_in_batch_is_its_entry_only(steps, alone, max_batch):
    p = robouniview.Policy(WEIGHTS, max_robots=3, max_batch=max_batch)
    st = steps[0]
    p.step_robot(1, *args(st))  # robot 1 has one step of history
    bad_image = np.zeros((10, 10, 3), np.uint8)
    batch = [
        (0, *args(st)),
        (1, bad_image, *args(st)[1:]),  # an image of the wrong size
        (7, *args(st)),  # not a slot
        (2, *args(st)[:-1]),  # a tuple of 6
        "not a request",
        dict(as_dict(2, st), robot_obs="fifteen values"),
        as_dict(2, st),
    ]
    out = p.step_batch(batch)
    assert len(out) == len(batch)
    kinds = [type(a) for a in out]
    assert kinds == [robouniview.Action, ValueError, ValueError, ValueError, TypeError, TypeError, robouniview.Action], out
    assert "static camera" in str(out[1]), out[1]
    assert "robot" in str(out[2]) and "7" in str(out[2]), out[2]
    assert "robot state" in str(out[5]), out[5]
    for a in (out[0], out[6]):
        assert rel_err(a.as_array()[:6], alone[0][0][:6]) <= BATCH_REL_TOL
    # The bad robot's history is as it was: its next good step is its second episode step.
    assert [p.robot_steps(r) for r in range(3)] == [1, 1, 1]
    a = p.step_robot(1, *args(steps[1]))
    assert rel_err(a.as_array()[:6], alone[1][0][:6]) <= BATCH_REL_TOL
    assert a.gripper == alone[1][0][6]


def test_robot_ids_are_checked(policy):
    p = robouniview.Policy(WEIGHTS, max_robots=2)
    x = synthetic_inputs()
    with pytest.raises(ValueError, match="robot"):
        p.step_robot(2, **x)
    with pytest.raises(ValueError, match="negative"):
        p.step_robot(-1, **x)
    with pytest.raises(TypeError, match="robot"):
        p.step_robot("one", **x)
    with pytest.raises(ValueError, match="robot"):
        p.reset_robot(2)
    with pytest.raises(ValueError, match="robot"):
        p.robot_steps(2)
    with pytest.raises(TypeError, match="requests"):
        p.step_batch(3)
    assert p.step_batch([]) == []
    p.step_robot(1, **x)
    assert (p.robot_steps(0), p.robot_steps(1), p.steps_since_reset) == (0, 1, 0)
    p.step(**x)
    assert (p.robot_steps(0), p.steps_since_reset) == (1, 1)
    p.reset_robot(1)
    assert (p.robot_steps(0), p.robot_steps(1)) == (1, 0)
    p.reset()
    assert p.robot_steps(0) == 0 and p.steps_since_reset == 0
