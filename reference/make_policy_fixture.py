#!/usr/bin/env python3
"""Write the end-to-end tiny policy: a weight file and one recorded episode
(docs/fixtures.md, section "Policy weights and episode fixtures").

    python reference/make_policy_fixture.py [--seed 0] [--out tests/fixtures]
                                            [--tokenizer weights/tokenizer_tiny.json]
                                            [--media-every-step]

Writes, under --out (relative paths are taken from the repository root):

* ``policy_tiny.safetensors``: a weight file (``robouniview.format`` = ``weights``) of ONE tiny
  RoboUniView model: the tiny vision half exactly as ``make_fixtures.py`` builds it (same
  builder functions and seeds, so the ViT, UVFormer, alignment layer, PETR and perceiver
  tensors equal those of ``uvformer_tiny.safetensors`` value for value) and the tiny decoder
  and policy head exactly as ``make_decoder_fixtures.py`` builds them (its first sub-seed, so
  the same weights as ``decoder_tiny.safetensors``; see the gripper-probability check below).
  The configuration and the tokenizer travel in the metadata.
* ``episode_tiny.safetensors``: a recorded episode (``robouniview.format`` = ``episode``) of
  20 control steps: camera images, calibrations (the gripper camera moves), robot state,
  instruction and reset flag per step, and what the model does with them: token ids, media
  tokens (some steps), pooled vector, LSTM input and output, action and gripper probability.

Each step is docs/model.md §0 end to end, the colleagues' reference modules chained: Pillow
bicubic resize + normalisation -> open_clip ViT of both cameras (tokens before ln_post) ->
reference points from the step's calibration -> UVFormer -> + sine position -> alignment layer
= media[0:400]; gripper tokens + PETR -> perceiver = media[400:464]; prompt -> tokenizer ->
gated cross-attention MPT decoder (hidden_states[-1]) -> max-pool -> + state embedding -> LSTM
with the 12-step window rule -> heads.

Checks before writing (all must pass):
* the vision weights equal ``uvformer_tiny.safetensors``'s, and the chained vision function run
  on that fixture's images and calibration reproduces its ``expected.*`` stages (media
  included); the decoder weights equal ``decoder_tiny.safetensors``'s when the sub-seeds agree,
  and the chained decoder half then reproduces that fixture's actions;
* step 0's media equal a direct call of ``VisionFusion`` on tokens of the ViT run submodule by
  submodule and reference points from the authors' ``generate_reference_points`` with OpenCV;
* per step, the reference points equal the authors' code (OpenCV) and a scalar float64
  evaluation, with no projected point within 1e-6 px of a decision boundary;
* the chained episode equals ``make_decoder_fixtures.run_episode`` (upstream-shaped LSTM history
  code, checked there against the one-rule window form) fed with the chained media;
* an independent float64 evaluation of the whole chain (docs/model.md formulas, state dict only:
  ``make_fixtures.run_float64_spec``, ``robouniview_ref/spec64.py``,
  ``make_decoder_fixtures.float64_spec``) agrees with every stored stage (relative error < 1e-4)
  and makes the same gripper decisions;
* every gripper probability is at least 1e-3 away from 0.5 and both gripper decisions occur
  (otherwise the recorded inputs are drawn again from the next input variant, and after 10
  variants the decoder weights from the next sub-seed; seed 0 ends at input variant 2 with the
  decoder fixture's weights, sub-seed 0);
* typical replay mistakes (a gripper calibration frozen at step 0, the reset ignored) move a
  stored stage by a relative error above 1e-2.

Byte-reproducible: the same seed, tokenizer file and library versions give the same bytes.
"""

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import open_clip
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
import make_decoder_fixtures as mdf  # noqa: E402  (decoder builder, episode runner, float64 check)
import make_fixtures as mf  # noqa: E402  (ViT / fusion builders, image helpers, writer)
from robouniview_ref import camera, spec64  # noqa: E402
from robouniview_ref import decoder as dec  # noqa: E402
from robouniview_ref.fusion import VisionFusion  # noqa: E402

import tokenizers  # noqa: E402
from tokenizers import Tokenizer  # noqa: E402

try:
    import cv2
    HAVE_CV2 = True
except ImportError:
    cv2 = None
    HAVE_CV2 = False

REPO_ROOT = Path(__file__).resolve().parent.parent
SCRIPT_NAME = "reference/make_policy_fixture.py"
WEIGHTS_NAME = "policy_tiny.safetensors"
EPISODE_NAME = "episode_tiny.safetensors"

mf._ST_DTYPES.setdefault(np.dtype(np.uint32), "U32")

MAX_TOKENS = mdf.MAX_TOKENS
GRIPPER_MARGIN = mdf.GRIPPER_MARGIN
PETR_FOV = 75.0          # hard-coded in the authors' PETR (cam(..., 84, 84, 75))
BOUNDARY_MARGIN = 1e-6   # px: no projected point closer than this to an integer or image edge
INPUT_TRIES = 10         # input variants tried per decoder sub-seed (see make())

# The episode: subtasks of (instruction, number of steps); reset() before each subtask.
# Subtask 1 has 15 steps (t = 13, 14, 15 re-run the LSTM over the last 12 features), subtask 2
# has 5. The instructions are those of the decoder fixture (one is truncated at 32 tokens).
SUBTASKS = [
    [("push the pink block to the left", 4), ("  open the drawer\n", 4), (mdf.LONG, 4),
     ("Place the pink block in the sliding cabinet, please.", 3)],
    [("rotate the blue block right \u2014 gently, cafe\u0301 style", 3),
     ("push the pink block to the left", 2)],
]
# Gripper action obs[14] per step: +1 open, -1 closed (both in each subtask).
GRIPPER_OBS = [1, 1, 1, 1, -1, -1, -1, -1, -1, -1, 1, 1, 1, 1, 1] + [1, 1, -1, -1, -1]

# The gripper camera's trajectory: look_at keyframes (step, eye, target, up), smoothstep
# interpolation in between. Step 0 is the "seen" gripper pose of uvformer_tiny; around step 7
# the camera looks up and out of the unified-view volume and sees little of the grid; the last
# keyframe is the "unseen" gripper pose. The static camera is CALVIN's ("seen") throughout.
GRIPPER_KEYS = [
    (0, [0.06, -0.14, 0.62], [0.36, 0.06, -0.31], [1.0, 0.1, 0.3]),
    (7, [0.42, 0.36, 0.80], [1.40, 1.30, 1.25], [0.3, -0.2, 1.0]),
    (12, [0.10, 0.05, 0.70], [0.40, -0.20, -0.20], [1.0, 0.2, 0.3]),
    (19, [-0.22, 0.18, 0.5], [0.38, -0.12, -0.25], [0.2, 1.0, 0.4]),
]
# Steps whose media tokens are stored (all steps with --media-every-step): the first step, the
# step where the gripper camera sees least of the grid, the last steps before and after the
# window limit, the first step after the reset, the last step.
MEDIA_STEPS = (0, 7, 12, 14, 15, 19)


# --------------------------------------------------------------------------------------------
# The recorded inputs. Only + - * / and integer noise (no libm), as make_fixtures.py's images.
# --------------------------------------------------------------------------------------------
def smoothstep_pose(s: int) -> dict:
    for (a, ea, ta, ua), (b, eb, tb, ub) in zip(GRIPPER_KEYS, GRIPPER_KEYS[1:]):
        if a <= s <= b:
            t = (s - a) / (b - a)
            w = t * t * (3 - 2 * t)
            lerp = lambda p, q: [x + (y - x) * w for x, y in zip(p, q)]  # noqa: E731
            return {"eye": lerp(ea, eb), "target": lerp(ta, tb), "up": lerp(ua, ub), "fov": 75.0}
    raise ValueError(s)


def step_cameras(s: int) -> list:
    """The calibration of step s, as the authors' evaluation builds it from the CALVIN cameras
    (make_fixtures.scene_cameras): the static camera of the "seen" scene, the moving gripper."""
    scene = {"static": mf.SCENES["seen"]["static"], "gripper": smoothstep_pose(s)}
    return mf.scene_cameras(scene)


def _ellipse(img, y, x, cy, cx, ry, rx, col):
    r2 = ((y - cy) / ry) ** 2 + ((x - cx) / rx) ** 2
    inside = r2 < 1.0
    shade = 1.0 - 0.35 * r2
    for c in range(3):
        img[..., c] = np.where(inside, col[c] * shade, img[..., c])


def step_images(base_s: np.ndarray, base_g: np.ndarray, s: int):
    """Images of step s: a fixed scene (make_fixtures.natural_image) with objects that move
    smoothly from step to step. Static: a red block pushed along a curve and the dark gripper
    box crossing the table. Gripper: a blue object drifting through the view, and the view
    washing out towards a bright wall while the camera looks up (steps 4-10)."""
    h, w = base_s.shape[:2]
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img = base_s.astype(np.float64)
    _ellipse(img, y, x, 140.0 - 5.0 * s + 0.2 * s * s, 45.0 + 6.5 * s, 16.0, 12.0, (220.0, 60.0, 40.0))
    y0, x0 = 40.0 + 3.0 * s, 150.0 - 4.0 * s
    m = (y >= y0) & (y < y0 + 12.0) & (x >= x0) & (x < x0 + 18.0)
    img[m] = (30.0, 30.0, 35.0)
    rgb_static = np.clip(np.rint(img), 0, 255).astype(np.uint8)

    h, w = base_g.shape[:2]
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img = base_g.astype(np.float64)
    d = (s - 7.0) / 4.0
    a = 0.6 * max(0.0, 1.0 - d * d)
    img = img * (1.0 - a) + 170.0 * a
    _ellipse(img, y, x, 60.0 - 2.0 * s, 10.0 + 3.5 * s, 10.0, 12.0, (40.0, 160.0, 220.0))
    rgb_gripper = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return rgb_static, rgb_gripper


def make_episode(seed: int, variant: int = 0) -> list:
    rs = np.random.RandomState(5000 + 1000 * seed + variant)
    base_s = mf.natural_image(rs, 200, 200)
    base_g = mf.natural_image(rs, 84, 84)
    steps = []
    s = 0
    joints = rs.uniform(-2.0, 2.0, 7)
    orn = np.array([3.141592653589793 + rs.uniform(-0.2, 0.2), rs.uniform(-0.2, 0.2), rs.uniform(-1.5, 1.5)])
    for sub in SUBTASKS:
        first = True
        for text, n in sub:
            for _ in range(n):
                cams = step_cameras(s)
                rgb_static, rgb_gripper = step_images(base_s, base_g, s)
                # CALVIN robot_obs: tcp position (3), tcp euler angles (3), gripper width,
                # 7 joint angles, gripper action. The tcp sits 0.1 m below the gripper camera.
                pos = np.array(smoothstep_pose(s)["eye"]) - np.array([0.0, 0.0, 0.1])
                orn = orn + rs.uniform(-0.04, 0.04, 3)
                joints = joints + rs.uniform(-0.03, 0.03, 7)
                grip = float(GRIPPER_OBS[s])
                width = rs.uniform(0.05, 0.08) if grip > 0 else rs.uniform(0.0, 0.02)
                obs = np.concatenate([pos, orn, [width], joints, [grip]]).astype(np.float32)
                steps.append({"instruction": text, "reset": first, "robot_obs": obs, "cams": cams,
                              "rgb_static": rgb_static, "rgb_gripper": rgb_gripper})
                first = False
                s += 1
    assert len(steps) == len(GRIPPER_OBS)
    return steps


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------
def build_vision(seed: int):
    """The tiny vision half exactly as make_fixtures.py builds it (make_vit_fixture and
    make_uvformer_fixture): same builder functions, same seeds."""
    vit = mf.build_vit(mf.TINY, seed)
    torch.manual_seed(seed + 2000)
    fusion = VisionFusion(mf.TINY["width"], mf.UV_TINY, mf.PETR_TINY, mf.PERCEIVER_TINY).eval()
    mf.randomize_fusion_(fusion, torch.Generator().manual_seed(seed + 2000), mf.UV_TINY)
    return vit, fusion


UV_GRID = camera.create_uv_grid(camera.uv_range_from_pc_range(mf.UV_TINY["pc_range"]), mf.UV_TINY["voxel"])
PETR_VIEW = camera.view_matrix_from_extrinsic(np.eye(4))  # the pose PETR sees at evaluation


def preprocess(rgb_static, rgb_gripper):
    """docs/model.md §1 for both cameras: [2, 3, S, S] f32 and the resized uint8 images."""
    S = mf.TINY["image_size"]
    resized = np.stack([mf.pil_resize(rgb_static, S, S), mf.pil_resize(rgb_gripper, S, S)])
    x = torch.stack([mf.normalize(r, mf.TINY["mean"], mf.TINY["std"]) for r in resized])
    return x, resized


@torch.no_grad()
def vision_step(vit, fusion, rgb_static, rgb_gripper, cams) -> dict:
    """Images + calibration of one step -> media [464, C] (docs/model.md §1-§5)."""
    x, resized = preprocess(rgb_static, rgb_gripper)
    tokens = mf.run_upstream(vit, x)["vit_tokens"]          # [2, P, C], before ln_post
    rp = camera.reference_points(cams, UV_GRID)
    ref32 = torch.from_numpy(rp["ref"]).float()
    vw = torch.from_numpy(rp["valid_weight"])
    hw = (cams[1]["height"], cams[1]["width"])
    out = fusion(tokens[0], tokens[1], ref32, vw, PETR_VIEW, hw, PETR_FOV)
    out.update({"x": x, "resized": resized, "vit_tokens": tokens, "rp": rp})
    return out


@torch.no_grad()
def decoder_step(lang, head, tok, cfg, instruction, media, robot_obs) -> dict:
    """Prompt + media + state of one step -> action (docs/model.md §6-§7); head carries the
    LSTM history between calls."""
    ids, full_len = dec.tokenize(tok, instruction, MAX_TOKENS)
    ids_t = torch.tensor([ids], dtype=torch.long)
    hidden = lang.policy_hidden(ids_t, media[None, None], cfg["hidden_layers"])
    r = head.step(hidden, torch.from_numpy(robot_obs)[None])
    return {"ids": ids, "full_len": full_len, "hidden": hidden[0], "pooled": r["pooled"][0],
            "feature": r["feature"][0], "lstm_out": r["lstm_out"][0], "action": r["action"][0],
            "gripper_prob": r["gripper_prob"][0], "rerun": r["rerun"]}


def run_chain(vit, fusion, lang, head, tok, cfg, steps, vision=None) -> tuple:
    """The whole episode, step by step. ``vision``: per-step vision outputs computed before
    (they do not depend on the decoder weights)."""
    if vision is None:
        vision = [vision_step(vit, fusion, st["rgb_static"], st["rgb_gripper"], st["cams"]) for st in steps]
    head.reset()
    res, t = [], 0
    for st, v in zip(steps, vision):
        if st["reset"]:
            head.reset()
            t = 0
        t += 1
        r = decoder_step(lang, head, tok, cfg, st["instruction"], v["media"], st["robot_obs"])
        r["t"] = t
        res.append(r)
    return vision, res


def rel_err(a, b) -> float:
    a, b = torch.as_tensor(a).double(), torch.as_tensor(b).double()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


def load(path: Path) -> tuple:
    from safetensors import safe_open
    with safe_open(str(path), framework="numpy") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata()


# --------------------------------------------------------------------------------------------
# Cross-checks against the colleagues' fixtures and an independent float64 chain
# --------------------------------------------------------------------------------------------
def check_against_uvformer_fixture(vit, fusion, fixtures: Path) -> None:
    path = fixtures / "uvformer_tiny.safetensors"
    if not path.exists():
        print(f"  {path.name} not found: skipped")
        return
    t, _ = load(path)
    mine = {mf.WEIGHT_PREFIX + k: v.numpy() for k, v in vit.state_dict().items()}
    mine.update({k: v.numpy() for k, v in fusion.state_dict().items()})
    theirs = {k: v for k, v in t.items() if not k.startswith(("input.", "expected."))}
    assert sorted(mine) == sorted(theirs), "the vision tensors differ in names from uvformer_tiny"
    for k in mine:
        assert np.array_equal(mine[k], theirs[k]), f"{k} differs from uvformer_tiny.safetensors"
    cams = mf.scene_cameras(mf.SCENES["seen"])
    for c in cams:
        assert np.array_equal(c["E"], t[f"input.calib.{c['name']}.extrinsic"])
        assert np.array_equal(c["K"], t[f"input.calib.{c['name']}.intrinsic"])
    v = vision_step(vit, fusion, t["input.rgb_static"], t["input.rgb_gripper"], cams)
    assert np.array_equal(v["resized"], t["expected.resized"])
    errs = {}
    for k in ("vit_tokens", "uv_tokens", "petr_pe", "gripper_tokens", "perceiver", "media"):
        errs[k] = rel_err(v[k], t[f"expected.{k}"])
        assert errs[k] < 1e-6, (k, errs[k])
    assert np.array_equal(v["rp"]["valid"].astype(np.uint8), t["expected.valid"])
    exact = all(np.array_equal(v[k].numpy(), t[f"expected.{k}"]) for k in errs)
    print(f"  {len(mine)} vision tensors equal uvformer_tiny.safetensors'; the chained vision "
          f"function on its images and calibration reproduces its stages "
          f"({'bit for bit' if exact else 'max rel err ' + format(max(errs.values()), '.1e')}: "
          + ", ".join(errs) + ")")


def check_against_decoder_fixture(lang, head, tok, cfg, sub_seed, fixtures: Path) -> None:
    path = fixtures / "decoder_tiny.safetensors"
    if not path.exists():
        print(f"  {path.name} not found: skipped")
        return
    t, meta = load(path)
    if meta.get("robouniview.seed") != str(sub_seed):
        print(f"  decoder_tiny.safetensors was drawn from sub-seed {meta.get('robouniview.seed')}, "
              f"this model from {sub_seed}: weights not compared")
        return
    mine = {"lang_encoder." + k: v.numpy() for k, v in lang.state_dict().items()}
    mine.update({"lm_head." + k: v.numpy() for k, v in head.state_dict().items()})
    theirs = {k: v for k, v in t.items() if not k.startswith(("input.", "expected."))}
    assert sorted(mine) == sorted(theirs), "the decoder tensors differ in names from decoder_tiny"
    for k in mine:
        assert np.array_equal(mine[k], theirs[k]), f"{k} differs from decoder_tiny.safetensors"
    S = int(t["input.steps"][0])
    head.reset()
    media, e = None, 0.0
    for s in range(S):
        p = f"input.step.{s}."
        if t[p + "reset"][0]:
            head.reset()
        if p + "media" in t:
            media = torch.from_numpy(t[p + "media"])
        r = decoder_step(lang, head, tok, cfg, t[p + "instruction"].tobytes().decode("utf-8"), media,
                         t[p + "robot_obs"])
        assert r["ids"] == t[f"expected.step.{s}.token_ids"].tolist()
        for k in ("pooled", "lstm_out", "action", "gripper_prob"):
            e = max(e, rel_err(r[k], t[f"expected.step.{s}.{k}"]))
        assert float(r["action"][6]) == float(t[f"expected.step.{s}.action"][6])
    assert e < 1e-6, e
    print(f"  {len(mine)} decoder tensors equal decoder_tiny.safetensors'; the chained decoder "
          f"half replays its {S} steps (max rel err {e:.1e}, same gripper decisions)")


@torch.no_grad()
def check_direct_fusion_call(vit, fusion, st, v0) -> None:
    """Step 0 by an independent route: ViT submodules by hand, the authors' reference points
    (OpenCV), and a direct call of the fusion module."""
    x, _ = preprocess(st["rgb_static"], st["rgb_gripper"])
    tokens = mf.run_by_hand(vit, x)["vit_tokens"]
    ref, valid, vw = mf.authors_reference_points(st["cams"], UV_GRID, use_cv2=HAVE_CV2)
    out = fusion(tokens[0], tokens[1], ref, vw[:, 0], PETR_VIEW, (84, 84), PETR_FOV)
    e = rel_err(out["media"], v0["media"])
    print(f"  step 0: media of the chain vs a direct VisionFusion call on hand-run ViT tokens and "
          f"the authors' reference points ({'OpenCV' if HAVE_CV2 else 'no OpenCV'}): rel err {e:.1e}")
    assert e < 1e-6, e


def check_reference_points(steps, vision) -> list:
    counts = []
    for s, (st, v) in enumerate(zip(steps, vision)):
        rp = v["rp"]
        ref_a, valid_a, vw_a = mf.authors_reference_points(st["cams"], UV_GRID, use_cv2=HAVE_CV2)
        assert torch.equal(ref_a, torch.from_numpy(rp["ref"]).float()), s
        assert torch.equal(valid_a, torch.from_numpy(rp["valid"])), s
        assert torch.equal(vw_a[:, 0], torch.from_numpy(rp["valid_weight"])), s
        ref_s, valid_s, behind_s, margin = spec64.reference_points_scalar(
            st["cams"], mf.UV_TINY["pc_range"], mf.UV_TINY["voxel"])
        assert np.array_equal(valid_s, rp["valid"]) and np.array_equal(ref_s, rp["ref"]), s
        assert margin > BOUNDARY_MARGIN, (s, margin)
        valid = rp["valid"]
        counts.append({
            "static": int(valid[:, 0::2].sum()), "gripper": int(valid[:, 1::2].sum()),
            "gripper_behind": int(behind_s[:, 1::2].sum()),
            "no_valid_level": int((valid.sum(1) == 0).sum()), "margin": margin})
    return counts


def float64_chain(vit, fusion, lang, head, steps, vision, res, cfg) -> dict:
    """docs/model.md §1-§7 in float64 from the state dicts (no module of the fp32 chain is run)."""
    sd_v = vit.state_dict()
    sd_f = {k: v.double() for k, v in fusion.state_dict().items()}
    C, G = mf.TINY["width"], mf.TINY["image_size"] // mf.TINY["patch_size"]
    Kp = camera.intrinsic_from_fov(PETR_FOV, 84)
    _, pe64 = spec64.petr(sd_f, mf.PETR_TINY, Kp, 84, 84, G, C)   # a constant of the model
    media64, steps64 = [], []
    for st, v in zip(steps, vision):
        t64 = mf.run_float64_spec(sd_v, mf.TINY, v["x"])["vit_tokens"]
        ref = torch.from_numpy(v["rp"]["ref"].astype(np.float32)).double()
        vw = torch.from_numpy(v["rp"]["valid_weight"]).double()
        u64 = spec64.uvformer(sd_f, mf.UV_TINY, t64[0], t64[1], ref, vw, C, G)
        lat = spec64.perceiver(sd_f, mf.PERCEIVER_TINY, t64[1] + pe64)
        m = torch.cat([u64["uv_tokens"], lat], 0)
        media64.append(m)
        steps64.append({"reset": st["reset"], "media": m.numpy(), "robot_obs": st["robot_obs"]})
    sd_d = {"lang_encoder." + k: v for k, v in lang.state_dict().items()}
    sd_d.update({"lm_head." + k: v for k, v in head.state_dict().items()})
    out = mdf.float64_spec(sd_d, cfg, mdf.POLICY, steps64, res)
    out["media"] = media64
    return out


@torch.no_grad()
def sensitivity(lang, head, tok, cfg, vit, fusion, steps, vision, res) -> None:
    """Replay mistakes the episode must catch."""
    msg = []
    # (1) the gripper calibration of step 0 used for every step (camera not updated)
    e1 = 0.0
    for s in (7, 12, 19):
        cams = [steps[s]["cams"][0], steps[0]["cams"][1]]
        v = vision_step(vit, fusion, steps[s]["rgb_static"], steps[s]["rgb_gripper"], cams)
        e1 = max(e1, rel_err(v["media"], vision[s]["media"]))
    msg.append(f"gripper calibration frozen at step 0 -> media {e1:.1e}")
    assert e1 > 1e-2, e1
    # (2) the reset ignored: the second subtask continues the first one's history
    _, res2 = run_chain(vit, fusion, lang, head, tok, cfg,
                        [dict(st, reset=(s == 0)) for s, st in enumerate(steps)], vision)
    e2 = max(rel_err(a["lstm_out"], b["lstm_out"]) for a, b in zip(res2, res))
    msg.append(f"reset ignored -> lstm_out {e2:.1e}")
    assert e2 > 1e-2, e2
    print("  the episode catches (relative error, max over steps): " + "; ".join(msg))


# --------------------------------------------------------------------------------------------
def versions(of_version) -> str:
    return (f"{SCRIPT_NAME}; torch {torch.__version__}; open_clip {open_clip.__version__}; "
            f"Pillow {Image.__version__}; numpy {np.__version__}; tokenizers {tokenizers.__version__}; "
            + (f"opencv {cv2.__version__}" if HAVE_CV2 else "opencv not installed")
            + (f"; open-flamingo {of_version}" if of_version else "; open-flamingo not installed"))


def make(seed: int, tok_path: Path, out: Path, media_every_step: bool) -> tuple:
    tok_text = tok_path.read_text(encoding="utf-8")
    tok = Tokenizer.from_str(tok_text)
    vocab = tok.get_vocab_size(with_added_tokens=True)
    media_id = tok.token_to_id("<image>")
    for t, want in (("<|endofchunk|>", vocab - 3), ("<image>", vocab - 2), ("<PAD>", vocab - 1)):
        assert tok.token_to_id(t) == want, f"{t} is not id {want}"
    cfg = dict(mdf.DECODER, vocab=vocab)
    assert mdf.MEDIA_DIM == mf.TINY["width"] and mdf.MEDIA_TOKENS == 400 + mf.PERCEIVER_TINY["latents"]

    vit, fusion = build_vision(seed)
    tf = open_clip.image_transform(mf.TINY["image_size"], is_train=False, mean=mf.TINY["mean"], std=mf.TINY["std"])
    # Every gripper probability must be at least GRIPPER_MARGIN away from 0.5, and both gripper
    # decisions must occur. Otherwise the recorded inputs are drawn again (variant 1, 2, ...;
    # up to INPUT_TRIES per decoder sub-seed), then the decoder weights (next sub-seed): the
    # first sub-seed is the one make_decoder_fixtures.py draws first, so the decoder weights
    # stay those of decoder_tiny.safetensors whenever some input variant works.
    for attempt in range(100 * INPUT_TRIES):
        sub_seed, variant = seed * 1000 + attempt // INPUT_TRIES, attempt % INPUT_TRIES
        steps = make_episode(seed, variant)
        vision = [vision_step(vit, fusion, st["rgb_static"], st["rgb_gripper"], st["cams"]) for st in steps]
        lang, head = mdf.build(cfg, mdf.POLICY, media_id, sub_seed)
        _, res = run_chain(vit, fusion, lang, head, tok, cfg, steps, vision)
        probs = [float(r["gripper_prob"]) for r in res]
        both = {float(r["action"][6]) for r in res} == {-1.0, 1.0}
        if min(abs(p - 0.5) for p in probs) >= GRIPPER_MARGIN and both:
            break
        print(f"decoder sub-seed {sub_seed}, input variant {variant}: "
              + (f"a gripper probability within {GRIPPER_MARGIN} of 0.5" if both else "one gripper decision only")
              + ", drawing again")
    else:
        raise RuntimeError("no sub-seed / input variant gave usable gripper probabilities")
    for st, v in zip(steps, vision):
        for i, img in enumerate((st["rgb_static"], st["rgb_gripper"])):
            assert torch.equal(tf(Image.fromarray(img, mode="RGB")), v["x"][i]), "preprocessing differs"
        assert v["media"].shape == (mdf.MEDIA_TOKENS, mdf.MEDIA_DIM)
    print(f"decoder and policy head: sub-seed {sub_seed}; recorded inputs: variant {variant}")
    print(f"  preprocessing of all {len(steps)} steps equals open_clip.image_transform")

    print("checks:")
    fixtures = REPO_ROOT / "tests" / "fixtures"
    check_against_uvformer_fixture(vit, fusion, fixtures)
    check_against_decoder_fixture(lang, head, tok, cfg, sub_seed, fixtures)
    check_direct_fusion_call(vit, fusion, steps[0], vision[0])
    counts = check_reference_points(steps, vision)
    print(f"  reference points of all steps equal the authors' code "
          f"({'with OpenCV ' + cv2.__version__ if HAVE_CV2 else 'without OpenCV'}) and the scalar "
          f"float64 evaluation; smallest distance to a decision boundary "
          f"{min(c['margin'] for c in counts):.1e} px")
    steps_m = [{"instruction": st["instruction"], "reset": st["reset"], "robot_obs": st["robot_obs"],
                "media": v["media"].numpy()} for st, v in zip(steps, vision)]
    ref_res = mdf.run_episode(lang, head, tok, steps_m, cfg)
    for a, b in zip(res, ref_res):
        assert a["ids"] == b["ids"] and a["t"] == b["t"] and a["rerun"] == b["rerun"]
        for k in ("hidden", "pooled", "feature", "lstm_out", "action", "gripper_prob"):
            assert torch.equal(a[k], b[k]), k
    print("  the chained episode equals make_decoder_fixtures.run_episode on the chained media "
          "(bit for bit; that runner checks the stateful LSTM history against the window rule)")
    f64 = float64_chain(vit, fusion, lang, head, steps, vision, res, cfg)
    msg = []
    for k in ("media", "pooled", "feature", "lstm_out", "action", "gripper_prob"):
        if k == "media":
            e = max(rel_err(v["media"], m) for v, m in zip(vision, f64["media"]))
        else:
            e = max(rel_err(r[k], b) for r, b in zip(res, f64[k]))
        msg.append(f"{k} {e:.1e}")
        assert e < 1e-4, (k, e)
    for r, b in zip(res, f64["action"]):
        assert float(r["action"][6]) == float(b[6]), "float64 chain makes another gripper decision"
    print("  fp32 chain vs float64 docs/model.md chain (max over steps of max|a-b|/max|b|): " + ", ".join(msg)
          + "; same gripper decisions")
    sensitivity(lang, head, tok, cfg, vit, fusion, steps, vision, res)

    # ---- the weight file ------------------------------------------------------------------
    config = {"vision": mf.TINY, "uvformer": mf.UV_TINY, "petr": mf.PETR_TINY,
              "perceiver": mf.PERCEIVER_TINY, "cameras": mf.CAMERAS, "decoder": cfg, "policy": mdf.POLICY}
    wt = {mf.WEIGHT_PREFIX + k: v.detach().contiguous().numpy() for k, v in vit.state_dict().items()}
    wt.update({k: v.detach().contiguous().numpy() for k, v in fusion.state_dict().items()})
    wt.update({"lang_encoder." + k: v.detach().contiguous().numpy() for k, v in lang.state_dict().items()})
    wt.update({"lm_head." + k: v.detach().contiguous().numpy() for k, v in head.state_dict().items()})
    gen = versions(lang.open_flamingo_version)
    wmeta = {
        "robouniview.format": "weights",
        "robouniview.version": "1",
        "robouniview.config": json.dumps(config),
        "robouniview.tokenizer": tok_text,
        "robouniview.seed": f"vision {seed}, decoder {sub_seed}",
        "robouniview.generator": gen,
    }
    wpath = out / WEIGHTS_NAME
    mf.save_safetensors(wt, wpath, wmeta)

    # ---- the episode ----------------------------------------------------------------------
    et = {"input.steps": np.array([len(steps)], np.uint32)}
    media_steps = range(len(steps)) if media_every_step else MEDIA_STEPS
    for s, (st, v, r) in enumerate(zip(steps, vision, res)):
        p = f"input.step.{s}."
        et[p + "rgb_static"] = st["rgb_static"]
        et[p + "rgb_gripper"] = st["rgb_gripper"]
        for c in st["cams"]:
            et[p + f"calib.{c['name']}.extrinsic"] = np.ascontiguousarray(c["E"], np.float64)
            et[p + f"calib.{c['name']}.intrinsic"] = np.ascontiguousarray(c["K"], np.float64)
        et[p + "robot_obs"] = st["robot_obs"]
        et[p + "instruction"] = np.frombuffer(st["instruction"].encode("utf-8"), np.uint8).copy()
        et[p + "reset"] = np.array([1 if st["reset"] else 0], np.uint8)
        e = f"expected.step.{s}."
        et[e + "token_ids"] = np.array(r["ids"], np.uint32)
        et[e + "valid"] = v["rp"]["valid"].astype(np.uint8)
        if s in media_steps:
            et[e + "media"] = v["media"].contiguous().numpy()
        for k in ("pooled", "feature", "lstm_out", "action", "gripper_prob"):
            et[e + k] = r[k].detach().contiguous().numpy().astype(np.float32)
    for k, a in et.items():
        assert a.dtype == np.uint8 or a.dtype == np.uint32 or np.all(np.isfinite(a)), k
    emeta = {
        "robouniview.format": "episode",
        "robouniview.version": "1",
        "robouniview.weights": f"{WEIGHTS_NAME} (expected.* are this model's outputs)",
        "robouniview.seed": f"{seed} (input variant {variant})",
        "robouniview.generator": gen,
    }
    epath = out / EPISODE_NAME
    mf.save_safetensors(et, epath, emeta)

    # ---- summary ------------------------------------------------------------------------
    print(f"\nepisode ({len(steps)} steps; media stored for steps "
          f"{'all' if media_every_step else ', '.join(map(str, MEDIA_STEPS))}):")
    print("  step  t          T     obs14  p(grip)  act6  gripper cam: valid behind | static valid | "
          "queries w/o valid level  instruction")
    for s, (st, r, c) in enumerate(zip(steps, res, counts)):
        T = f"{len(r['ids'])}" + (f"/{r['full_len']}" if r["full_len"] > MAX_TOKENS else "")
        print(f"  {s:4d} {r['t']:2d}{' reset' if st['reset'] else '      '}{' rerun' if r['rerun'] else '      '}"
              f" {T:6s} {st['robot_obs'][14]:+.0f}    {float(r['gripper_prob']):.4f}  {float(r['action'][6]):+.0f}"
              f"   {c['gripper']:5d} {c['gripper_behind']:6d} | {c['static']:5d} | {c['no_valid_level']:3d}"
              f"   {st['instruction'].strip()[:36]!r}")
    assert any(r["full_len"] > MAX_TOKENS for r in res)
    assert any(r["rerun"] for r in res) and sum(st["reset"] for st in steps) == 2
    assert len({float(st["robot_obs"][14]) for st in steps}) == 2
    print(f"  smallest |p - 0.5| {min(abs(float(r['gripper_prob']) - 0.5) for r in res):.4f}")
    return wpath, wt, epath, et


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="tests/fixtures",
                    help="output folder; a relative path is taken from the repository root")
    ap.add_argument("--tokenizer", default="weights/tokenizer_tiny.json",
                    help="tokenizer.json (written by reference/train_tokenizer.py)")
    ap.add_argument("--media-every-step", action="store_true",
                    help="store expected media for every step (about 1.7 MB more)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if not out.is_absolute():
        out = REPO_ROOT / out
    tok_path = Path(args.tokenizer)
    if not tok_path.is_absolute():
        tok_path = REPO_ROOT / tok_path

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    print(versions(dec.load_upstream_gated()[1]))

    wpath, wt, epath, et = make(args.seed, tok_path, out, args.media_every_step)
    mf.summary(wpath, wt)
    mf.summary(epath, et)
    total = 0
    print()
    for p in (wpath, epath):
        size = p.stat().st_size
        total += size
        print(f"{p} {size / 1e6:.2f} MB md5 {hashlib.md5(p.read_bytes()).hexdigest()}")
    if not args.media_every_step:
        assert total < 8e6, total
    return 0


if __name__ == "__main__":
    sys.exit(main())
