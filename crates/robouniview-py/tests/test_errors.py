"""Every bad input of the Rust API's tests (`policy_api.rs`, `camera.rs`, `robustness.rs`) raises
the documented Python exception with the runtime's message: ValueError naming the camera, the
tensor or the field; FileNotFoundError / ValueError for weight files; DeviceLost / OutOfMemory
for device faults. After the failures the policy still works and no failed step advanced the
history."""

import re

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

import robouniview
from robouniview import _robouniview
from conftest import TOKENIZER, WEIGHTS, synthetic_inputs


def step(policy, **changes):
    args = synthetic_inputs()
    args.update(changes)
    return policy.step(**args)


def camera_with(cam, extrinsic=None, intrinsic=None, size=None):
    e = cam.extrinsic if extrinsic is None else extrinsic
    k = cam.intrinsic if intrinsic is None else intrinsic
    w, h = (cam.width, cam.height) if size is None else size
    return robouniview.Camera(e, k, w, h)


def bad(f, exc, *parts):
    with pytest.raises(exc) as info:
        f()
    message = str(info.value)
    for p in parts:
        assert p in message, f"{p!r} not in {message!r}"
    return message


# --- step: the bad inputs of policy_api.rs and camera.rs ------------------------------------


def test_bad_step_inputs_are_named_value_errors(policy):
    policy.reset()
    cs, cg = robouniview.Camera.calvin_static(), robouniview.Camera.example_gripper()
    obs = synthetic_inputs()["robot_obs"]

    bad(lambda: step(policy, robot_obs=np.zeros(7, np.float32)), ValueError, "robot state", "7", "15")
    nan = obs.copy()
    nan[3] = np.nan
    bad(lambda: step(policy, robot_obs=nan), ValueError, "robot state", "NaN")
    inf64 = obs.astype(np.float64)
    inf64[2] = 1e300  # beyond float32: rounds to inf
    bad(lambda: step(policy, robot_obs=inf64), ValueError, "robot state", "inf")
    # An empty instruction runs the authors' 3-token prompt, with a warning (as the Rust API).
    empty = step(policy, instruction="   ")
    assert any("instruction is empty" in w for w in empty.warnings), empty.warnings
    policy.reset()
    big = np.zeros((200, 200, 3), np.uint8)
    bad(lambda: step(policy, rgb_gripper=big), ValueError, "gripper camera", "200x200", "84x84")
    k = cs.intrinsic
    k[1, 1] = np.inf
    bad(lambda: step(policy, calib_static=camera_with(cs, intrinsic=k)), ValueError, "static camera", "NaN or Inf")
    e = cg.extrinsic
    e[0, 3] = np.nan
    bad(lambda: step(policy, calib_gripper=camera_with(cg, extrinsic=e)), ValueError, "gripper camera", "NaN")
    k = cs.intrinsic
    k[0, 0] = 0.0
    bad(lambda: step(policy, calib_static=camera_with(cs, intrinsic=k)), ValueError, "static camera", "singular")
    e = cg.extrinsic
    e[0, 1] += 0.01
    bad(lambda: step(policy, calib_gripper=camera_with(cg, extrinsic=e)), ValueError, "gripper camera", "orthonormal")
    e = cg.extrinsic
    e[3, 0] = 0.5
    bad(lambda: step(policy, calib_gripper=camera_with(cg, extrinsic=e)), ValueError, "gripper camera", "bottom row")
    bad(lambda: step(policy, calib_gripper=camera_with(cg, size=(0, 84))), ValueError, "gripper camera", "empty")

    # Python-side checks of the same inputs: dtype, shape, kind.
    bad(lambda: step(policy, rgb_static=np.zeros((200, 200, 3), np.float32)), ValueError, "static camera image", "uint8")
    bad(lambda: step(policy, rgb_static=np.zeros((200, 200), np.uint8)), ValueError, "static camera image", "[H, W, 3]")
    bad(lambda: step(policy, rgb_gripper=np.zeros((84, 84, 4), np.uint8)), ValueError, "gripper camera image", "(84, 84, 4)")
    bad(lambda: step(policy, rgb_gripper=np.zeros((0, 84, 3), np.uint8)), ValueError, "gripper camera image", "> 0")
    bad(lambda: step(policy, rgb_static=[[0, 0, 0]]), TypeError, "static camera image", "numpy.ndarray")
    bad(lambda: step(policy, robot_obs=np.zeros(15, np.int64)), ValueError, "robot state", "float32 or float64")
    bad(lambda: step(policy, robot_obs=np.zeros((3, 5), np.float32)), ValueError, "robot state", "(3, 5)")
    bad(lambda: step(policy, robot_obs="fifteen values"), TypeError, "robot state")
    bad(lambda: step(policy, instruction=b"open the drawer"), TypeError, "instruction", "expected a str", "bytes")
    # A str Python can hold but UTF-8 cannot encode: the right kind with unusable contents.
    bad(lambda: step(policy, instruction="open the \udc80drawer"), ValueError, "instruction", "surrogate")
    with pytest.raises(TypeError):
        step(policy, calib_static={"extrinsic": np.eye(4)})

    # The policy still works, and no failed step advanced the history.
    assert policy.steps_since_reset == 0
    a = step(policy)
    assert np.all(np.isfinite(a.as_array()))
    assert policy.steps_since_reset == 1


def test_bad_camera_constructions_are_named_value_errors():
    bad(lambda: robouniview.Camera(np.eye(4)[:3], np.eye(3), 84, 84), ValueError, "camera extrinsic", "4x4")
    bad(lambda: robouniview.Camera(np.eye(4), np.eye(4), 84, 84), ValueError, "camera intrinsic", "3x3")
    bad(lambda: robouniview.Camera(np.eye(4), np.eye(3), -1, 84), ValueError, "camera width", "negative")
    bad(lambda: robouniview.Camera("eye", np.eye(3), 84, 84), TypeError, "camera extrinsic")
    bad(lambda: robouniview.Camera.from_calvin(list(range(15)), 75.0, 84, 84), ValueError, "view matrix", "16", "15")
    robouniview.Camera.calvin_static().validate("static")
    empty = camera_with(robouniview.Camera.calvin_static(), size=(0, 0))
    bad(lambda: empty.validate("static"), ValueError, "static camera calibration", "empty")


def test_warnings_for_truncation_and_blind_cameras(policy):
    policy.reset()
    a = step(policy, instruction="push the pink block to the left and then " * 6)
    assert any("truncated to 32" in w for w in a.warnings), a.warnings
    far = robouniview.Camera.look_at([30.0, 30.0, 0.5], [31.0, 30.0, 0.5], [0.0, 0.0, 1.0], 75.0, 84, 84)
    a = step(policy, calib_gripper=far)
    assert any("gripper camera sees none" in w for w in a.warnings), a.warnings
    assert np.all(np.isfinite(a.as_array()))


def test_strided_images_give_the_same_action_as_contiguous_ones(policy):
    """A non-C-contiguous image (calvin_env's `rgb[:, :, :3]` of an RGBA buffer, a flipped view)
    is copied once and gives a bit-identical action."""
    args = synthetic_inputs(3)
    rgba = np.zeros((200, 200, 4), np.uint8)
    rgba[:, :, :3] = args["rgb_static"][::-1]
    view = rgba[:, :, :3]
    flipped = args["rgb_gripper"][:, ::-1]
    assert not view.flags.c_contiguous and not flipped.flags.c_contiguous
    policy.reset()
    a = policy.step(**{**args, "rgb_static": view, "rgb_gripper": flipped})
    policy.reset()
    b = policy.step(**{**args, "rgb_static": np.ascontiguousarray(view), "rgb_gripper": np.ascontiguousarray(flipped)})
    assert np.array_equal(a.as_array(), b.as_array()) and a.gripper_prob == b.gripper_prob


# --- weight files: the broken files of robustness.rs ----------------------------------------


def tensors_and_metadata():
    with safe_open(str(WEIGHTS), "np") as f:
        meta = f.metadata()
    return {k: v.copy() for k, v in load_file(str(WEIGHTS)).items()}, meta


def test_missing_truncated_and_corrupted_weight_files(tmp_path):
    data = WEIGHTS.read_bytes()
    absent = tmp_path / "absent.safetensors"
    bad(lambda: robouniview.Policy(absent), FileNotFoundError, "absent.safetensors")
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(data[: len(data) // 2])
    bad(lambda: robouniview.Policy(truncated), ValueError, "truncated.safetensors", "not a valid safetensors file")
    corrupted = tmp_path / "corrupted.safetensors"
    corrupted.write_bytes(data[:8] + b"#" * 32 + data[40:])
    bad(lambda: robouniview.Policy(str(corrupted)), ValueError, "corrupted.safetensors", "not a valid safetensors file")
    tiny = tmp_path / "tiny.safetensors"
    tiny.write_bytes(b"abc")
    bad(lambda: robouniview.Policy(tiny), ValueError, "tiny.safetensors")
    bad(lambda: robouniview.Policy(WEIGHTS, tokenizer=tmp_path / "absent.json"), FileNotFoundError, "absent.json")
    not_json = tmp_path / "tokenizer.json"
    not_json.write_text("{")
    bad(lambda: robouniview.Policy(WEIGHTS, tokenizer=not_json), ValueError, "tokenizer.json", "not a tokenizer.json")


def test_wrong_dtype_and_nan_weight_are_named(tmp_path):
    t, meta = tensors_and_metadata()
    t["perceiver.latents"] = t["perceiver.latents"].view(np.int32)
    t["lm_head.embed_state.weight"].flat[0] = np.nan
    path = tmp_path / "dtype.safetensors"
    save_file(t, str(path), metadata=meta)
    bad(lambda: robouniview.Policy(path), ValueError, "perceiver.latents", "I32", "lm_head.embed_state.weight", "NaN", "2 problems")


def test_missing_tensors_are_listed_in_one_error(tmp_path):
    t, meta = tensors_and_metadata()
    dropped = ["uvformer.query_embed.weight", "lm_head.rnn.weight_hh_l2", "vision_encoder.visual.ln_pre.bias"]
    for d in dropped:
        del t[d]
    path = tmp_path / "missing.safetensors"
    save_file(t, str(path), metadata=meta)
    bad(lambda: robouniview.Policy(path), ValueError, "3 problems", *dropped)


def test_configuration_that_contradicts_the_tensors(tmp_path):
    t, meta = tensors_and_metadata()
    cfg = meta["robouniview.config"]
    assert '"lstm_hidden": 32' in cfg
    path = tmp_path / "contradict.safetensors"
    save_file(t, str(path), metadata={**meta, "robouniview.config": cfg.replace('"lstm_hidden": 32', '"lstm_hidden": 48')})
    bad(lambda: robouniview.Policy(path), ValueError, "lm_head.rnn.weight_hh_l0", "[192, 48]", "[128, 32]")
    path = tmp_path / "notjson.safetensors"
    save_file(t, str(path), metadata={**meta, "robouniview.config": "not json"})
    bad(lambda: robouniview.Policy(path), ValueError, "invalid JSON")


def test_extra_tensor_is_a_warning(tmp_path):
    t, meta = tensors_and_metadata()
    t["something.unexpected"] = np.zeros(2, np.float32)
    path = tmp_path / "extra.safetensors"
    save_file(t, str(path), metadata=meta)
    p = robouniview.Policy(path)
    assert any("something.unexpected" in w for w in p.load_warnings), p.load_warnings
    assert p.config["policy"]["lstm_hidden"] == 32
    assert p.adapter["name"] and p.adapter["kernels"] in ("cpu", "gpu")
    assert p.weights == str(path) and p.load_ms > 0


def test_unknown_backend_and_adapter():
    bad(lambda: robouniview.Policy(WEIGHTS, backend="cuda"), ValueError, "backend", "unknown backend `cuda`")
    bad(lambda: robouniview.Policy(WEIGHTS, adapter="no-such-adapter-name"), robouniview.DeviceError, "no GPU adapter matches")


def test_tokenizer_file_is_accepted():
    p = robouniview.Policy(WEIGHTS, tokenizer=TOKENIZER)
    a = p.step(**synthetic_inputs())
    assert np.all(np.isfinite(a.as_array()))


# --- device faults ---------------------------------------------------------------------------


def test_lost_device_raises_device_lost_and_a_reload_works():
    # A device of its own: losing the shared one would take the other tests' policies with it.
    p = robouniview.Policy(WEIGHTS, own_device=True)
    first = p.step(**synthetic_inputs())
    p._lose_device_for_tests()
    with pytest.raises(robouniview.DeviceLost) as info:
        p.step(**synthetic_inputs())
    assert "load it again" in str(info.value)
    assert isinstance(info.value, robouniview.DeviceError) and isinstance(info.value, RuntimeError)
    del p
    again = robouniview.Policy(WEIGHTS).step(**synthetic_inputs())
    assert np.array_equal(first.as_array(), again.as_array())


@pytest.mark.parametrize(
    "kind, exc, message",
    [
        ("DeviceLost", robouniview.DeviceLost, "GPU device lost: reset (drop the runtime and load it again)"),
        ("OutOfMemory", robouniview.OutOfMemory, "out of GPU memory: 512 MB buffer"),
        ("Device", robouniview.DeviceError, "device request failed: refused"),
        ("Gpu", RuntimeError, "GPU error: validation"),
        ("Config", ValueError, "configuration: bad"),
        ("NotFound", FileNotFoundError, "weights.safetensors: entity not found"),
    ],
)
def test_error_kinds_map_to_the_documented_exceptions(kind, exc, message):
    arg = {"DeviceLost": "reset", "OutOfMemory": "512 MB buffer", "Device": "refused", "Gpu": "validation",
           "Config": "bad", "NotFound": "weights.safetensors"}[kind]
    with pytest.raises(exc, match=re.escape(message)) as info:
        _robouniview._raise_error_for_tests(kind, arg)
    assert str(info.value) == message
    assert not isinstance(info.value, robouniview.DeviceError) or kind in ("DeviceLost", "OutOfMemory", "Device")
