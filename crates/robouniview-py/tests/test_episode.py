"""The committed episode fixture replayed through the Python API gives the fixture's actions
within the tolerance of `robouniview verify` (relative error <= 1e-4 with f32 weights, gripper
decisions identical), with each step's calibrations, reset flags and instructions."""

import numpy as np
import pytest

import robouniview
from conftest import REL_TOL, WEIGHTS, recorded_steps, rel_err


def replay(policy, steps, freeze_gripper_calibration=False):
    """(arm, gripper, gripper_prob) per step; `freeze_gripper_calibration` is a replay mistake
    (the authors rebuild the gripper calibration every step), used as a negative control."""
    policy.reset()
    out = []
    for st in steps:
        if st.reset:
            policy.reset()
        calib_gripper = steps[0].calib_gripper if freeze_gripper_calibration else st.calib_gripper
        a = policy.step(st.rgb_static, st.rgb_gripper, st.calib_static, calib_gripper, st.robot_obs, st.instruction)
        out.append((a.arm, a.gripper, a.gripper_prob, a))
    return out


def errors(steps, got):
    arm = max(rel_err(a[0], st.expected_action[:6]) for st, a in zip(steps, got))
    arm_abs = max(float(np.max(np.abs(a[0] - st.expected_action[:6]))) for st, a in zip(steps, got))
    prob = max(rel_err([a[2]], [st.expected_gripper_prob]) for st, a in zip(steps, got))
    mismatches = sum(a[1] != st.expected_action[6] for st, a in zip(steps, got))
    return arm, arm_abs, prob, mismatches


def test_episode_fixture_through_python(policy, episode):
    steps = recorded_steps(episode)
    assert len(steps) == 20 and sum(st.reset for st in steps) == 2
    got = replay(policy, steps)
    arm, arm_abs, prob, mismatches = errors(steps, got)
    print(
        f"\nepisode_tiny through Python ({len(steps)} steps): action.arm max abs {arm_abs:.3e} rel {arm:.3e}, "
        f"gripper_prob rel {prob:.3e}, gripper mismatches {mismatches} (tolerance rel <= {REL_TOL:.0e}, exact)"
    )
    assert mismatches == 0
    assert arm <= REL_TOL, arm
    assert prob <= REL_TOL, prob
    # Step 8's instruction has 45 tokens: the runtime truncates and says so.
    assert any("truncated to 32" in w for w in got[8][3].warnings), got[8][3].warnings
    assert all(a[3].as_array()[6] == a[1] for a in got)
    assert policy.steps_since_reset == 5  # the second subtask: steps 15-19


def test_frozen_gripper_calibration_is_detected(policy, episode):
    """The negative control: the same replay with the gripper calibration of step 0 at every step
    (a wrapper that forgets to recompute it) is far outside the tolerance."""
    steps = recorded_steps(episode)
    arm, _, _, _ = errors(steps, replay(policy, steps, freeze_gripper_calibration=True))
    assert arm > 100 * REL_TOL, arm


def test_episode_fixture_with_f16_weights(episode):
    """weights_f16=True: floats within the f16 tolerance of `verify --weights-f16` (5e-2), every
    gripper decision identical."""
    steps = recorded_steps(episode)
    p = robouniview.Policy(WEIGHTS, weights_f16=True)
    assert p.weights_f16
    arm, _, prob, mismatches = errors(steps, replay(p, steps))
    print(f"\nepisode_tiny, f16 weights: action.arm rel {arm:.3e}, gripper_prob rel {prob:.3e}, gripper mismatches {mismatches}")
    assert mismatches == 0
    assert arm <= 5e-2 and prob <= 5e-2, (arm, prob)
    assert arm > 0.0  # f16 storage really took effect


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_robot_obs_dtypes_and_sequences_agree(policy, episode, dtype):
    """robot_obs as float32, float64 or a list gives the same action (float64 is rounded to
    float32, as the authors' wrapper does)."""
    st = recorded_steps(episode)[0]
    policy.reset()
    a = policy.step(st.rgb_static, st.rgb_gripper, st.calib_static, st.calib_gripper, st.robot_obs.astype(dtype), st.instruction)
    policy.reset()
    b = policy.step(st.rgb_static, st.rgb_gripper, st.calib_static, st.calib_gripper, [float(v) for v in st.robot_obs], st.instruction)
    assert np.array_equal(a.as_array(), b.as_array())
