#!/usr/bin/env python3
"""Write the test fixtures of the robouniview engine (docs/fixtures.md).

    python reference/make_fixtures.py [--seed 0] [--out tests/fixtures]

Writes, under --out (relative paths are taken from the repository root):

* ``vit_tiny.safetensors``: a tiny CLIP vision tower (open_clip's own ``VisionTransformer``,
  image 56, patch 14, width 64, 2 layers, 4 heads, MLP 256, QuickGELU) with randomised
  weights under the authors' names (``vision_encoder.visual.*``), two camera images
  (``input.*``) and every intermediate stage of docs/model.md §1 and §2 (``expected.*``).
* ``resize.safetensors``: byte-exact cases of Pillow's bicubic resize (``resize.<name>.*``).
* ``uvformer_tiny.safetensors`` and ``uvformer_tiny_unseen.safetensors``: the same ViT, weights
  and images plus a tiny UVFormer, alignment layer, PETR and perceiver (``robouniview_ref``,
  ported from the authors' code), CALVIN camera calibrations (``input.calib.*``) and every stage
  of docs/model.md §3-§5: reference points, decoder layers, sine position, media tokens. The two
  files differ only in the camera poses (``_unseen``: another static camera and fov, another
  gripper pose).

Everything is a function of ``--seed`` alone: running the script twice gives byte-identical
files (on the same machine and library versions; see reference/README.md).

The reference is tied to upstream code on purpose: the stage outputs are captured with forward
hooks while open_clip's ``VisionTransformer.forward`` runs, then checked against (1) the
submodules run by hand, (2) the model's public output (``ln_post`` of our tokens) and (3) an
independent float64 implementation of the formulas in docs/model.md §2 that reads only the state
dict. Preprocessing is checked against open_clip's own ``image_transform``. The UVFormer
fixtures are checked the same way: reference points against the authors' generate_reference_points
with the real OpenCV calls and a scalar float64 evaluation, every float stage against a float64
evaluation of docs/model.md §4-§5 (``robouniview_ref/spec64.py``).
"""

import argparse
import json
import struct
import sys
from pathlib import Path

import numpy as np
import PIL
import torch
import torch.nn.functional as F
from PIL import Image

import math

import open_clip
from open_clip.constants import OPENAI_DATASET_MEAN, OPENAI_DATASET_STD
from open_clip.transformer import QuickGELU, VisionTransformer
from torch import nn

from robouniview_ref import camera, spec64
from robouniview_ref.fusion import VisionFusion
from robouniview_ref.perceiver import PerceiverResampler

try:  # optional: checks the written-out OpenCV arithmetic bit for bit
    import cv2
    HAVE_CV2 = True
except ImportError:
    cv2 = None
    HAVE_CV2 = False

REPO_ROOT = Path(__file__).resolve().parent.parent
SCRIPT_NAME = "reference/make_fixtures.py"

# The tiny test configuration (docs/weights.md). mlp_dim = width * mlp_ratio.
TINY = {
    "image_size": 56,
    "patch_size": 14,
    "width": 64,
    "layers": 2,
    "heads": 4,
    "mlp_dim": 256,
    "act": "quick_gelu",
    "ln_eps": 1e-05,
    "mean": list(OPENAI_DATASET_MEAN),
    "std": list(OPENAI_DATASET_STD),
}

WEIGHT_PREFIX = "vision_encoder.visual."


# --------------------------------------------------------------------------------------------
# safetensors writer
#
# safetensors' own save_file serialises ``__metadata__`` from a Rust HashMap, so the order of
# the metadata keys (and with it the file's bytes) changes from run to run. This writer
# produces the same format (8-byte little-endian header length, JSON header padded with spaces
# to a multiple of 8, tensor data back to back) with a fixed key order, and the file is then
# read back with the safetensors library to prove it is valid.
# --------------------------------------------------------------------------------------------
_ST_DTYPES = {np.dtype(np.float64): "F64", np.dtype(np.float32): "F32", np.dtype(np.uint8): "U8"}


def save_safetensors(tensors: dict, path: Path, metadata: dict) -> None:
    for name, a in tensors.items():
        if a.dtype not in _ST_DTYPES:
            raise TypeError(f"{name}: unsupported dtype {a.dtype}")
    # Same order as safetensors itself: larger alignment first, then by name. With the header
    # padded to 8 bytes this keeps every f64 tensor 8-byte and every f32 tensor 4-byte aligned.
    names = sorted(tensors, key=lambda n: (-tensors[n].dtype.itemsize, n))
    header = {"__metadata__": {k: metadata[k] for k in sorted(metadata)}}
    offset = 0
    blobs = []
    for n in names:
        a = np.ascontiguousarray(tensors[n])
        b = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes(order="C")
        header[n] = {
            "dtype": _ST_DTYPES[a.dtype],
            "shape": list(a.shape),
            "data_offsets": [offset, offset + len(b)],
        }
        offset += len(b)
        blobs.append(b)
    h = json.dumps(header, separators=(",", ":")).encode("utf-8")
    h += b" " * (-len(h) % 8)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)

    # Read it back with the reference implementation.
    from safetensors import safe_open

    with safe_open(str(path), framework="numpy") as f:
        assert f.metadata() == metadata, "metadata did not survive the round trip"
        assert sorted(f.keys()) == sorted(tensors)
        for n in tensors:
            got = f.get_tensor(n)
            assert got.dtype == tensors[n].dtype and np.array_equal(got, tensors[n]), n


# --------------------------------------------------------------------------------------------
# Images. Only + - * / and integer noise, so the pixels do not depend on the platform's libm.
# --------------------------------------------------------------------------------------------
def natural_image(rs: np.random.RandomState, h: int, w: int) -> np.ndarray:
    """Smooth shaded background, a few shaded objects, mild sensor noise."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    y /= h - 1
    x /= w - 1
    img = np.empty((h, w, 3), np.float64)
    for c in range(3):
        a, b, cc, d = rs.uniform(60, 190), rs.uniform(-70, 70), rs.uniform(-70, 70), rs.uniform(-60, 60)
        img[..., c] = a + b * x + cc * y + d * x * y
    # Ellipses with a radial shading (objects on a table).
    for _ in range(rs.randint(3, 6)):
        cy, cx = rs.uniform(0, 1, 2)
        ry, rx = rs.uniform(0.06, 0.3, 2)
        col = rs.uniform(0, 255, 3)
        r2 = ((y - cy) / ry) ** 2 + ((x - cx) / rx) ** 2
        inside = r2 < 1.0
        shade = 1.0 - 0.35 * r2
        for c in range(3):
            img[..., c] = np.where(inside, col[c] * shade, img[..., c])
    # Axis-aligned boxes (hard edges).
    for _ in range(rs.randint(1, 4)):
        y0, x0 = rs.uniform(0, 0.8, 2)
        y1, x1 = y0 + rs.uniform(0.05, 0.3), x0 + rs.uniform(0.05, 0.3)
        col = rs.uniform(0, 255, 3)
        m = (y >= y0) & (y < y1) & (x >= x0) & (x < x1)
        img[m] = col
    img += rs.randint(-8, 9, size=img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def hard_image(rs: np.random.RandomState, h: int, w: int) -> np.ndarray:
    """Saturated colours, hard edges, 1-px lines, a checkerboard and noise: the bicubic kernel
    overshoots on these, so the rounding and clamping of both passes are exercised."""
    sat = lambda: (rs.randint(0, 2, 3) * 255).astype(np.uint8)  # noqa: E731
    img = np.empty((h, w, 3), np.uint8)
    img[:] = sat()
    for _ in range(8):
        y0, x0 = rs.randint(0, h), rs.randint(0, w)
        y1, x1 = y0 + rs.randint(1, max(2, h // 3)), x0 + rs.randint(1, max(2, w // 3))
        img[y0:y1, x0:x1] = sat()
    for _ in range(3):  # one-pixel lines
        img[rs.randint(0, h), :] = sat()
        img[:, rs.randint(0, w)] = sat()
    # 1-px checkerboard in one corner region.
    ch, cw = max(2, h // 4), max(2, w // 4)
    yy, xx = np.mgrid[0:ch, 0:cw]
    img[:ch, -cw:] = np.where(((yy + xx) % 2 == 0)[..., None], 255, 0).astype(np.uint8)
    # Uniform noise patch.
    ny0, nx0 = rs.randint(0, h // 2 + 1), rs.randint(0, w // 2 + 1)
    patch = img[ny0:ny0 + h // 3 + 1, nx0:nx0 + w // 3 + 1]
    patch[:] = rs.randint(0, 256, size=patch.shape).astype(np.uint8)
    # Salt and pepper, per channel.
    m = rs.uniform(0, 1, size=img.shape) < 0.03
    img[m] = (rs.randint(0, 2, size=int(m.sum())) * 255).astype(np.uint8)
    return img


def pil_resize(img: np.ndarray, w: int, h: int) -> np.ndarray:
    """docs/model.md §1: Pillow's uint8 bicubic resize. Note Pillow takes (width, height)."""
    out = np.asarray(Image.fromarray(img, mode="RGB").resize((w, h), Image.BICUBIC))
    assert out.dtype == np.uint8 and out.shape == (h, w, 3)
    return np.ascontiguousarray(out)


def normalize(resized: np.ndarray, mean, std) -> torch.Tensor:
    """uint8 HWC -> f32 CHW, as torchvision ToTensor + Normalize do it (all in float32:
    x / 255, then (x - mean) / std)."""
    t = torch.from_numpy(resized).permute(2, 0, 1).contiguous().to(torch.float32).div(255)
    m = torch.tensor(mean, dtype=torch.float32)[:, None, None]
    s = torch.tensor(std, dtype=torch.float32)[:, None, None]
    return (t - m) / s


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------
def build_vit(cfg: dict, seed: int) -> VisionTransformer:
    torch.manual_seed(seed)
    assert cfg["act"] == "quick_gelu"
    model = VisionTransformer(
        image_size=cfg["image_size"],
        patch_size=cfg["patch_size"],
        width=cfg["width"],
        layers=cfg["layers"],
        heads=cfg["heads"],
        mlp_ratio=cfg["mlp_dim"] / cfg["width"],
        act_layer=QuickGELU,
        output_tokens=True,
    )
    assert model.transformer.resblocks[0].mlp.c_fc.out_features == cfg["mlp_dim"]
    randomize_(model, cfg)
    return model.eval()


@torch.no_grad()
def randomize_(model: VisionTransformer, cfg: dict) -> None:
    """Overwrite every parameter with random values of a sensible scale, so that no weight is
    trivially 0 or 1 (upstream init leaves LN at 1/0 and biases at 0, which hides bugs)."""
    D = cfg["width"]
    ln_params = set()
    for mod in model.modules():
        if isinstance(mod, torch.nn.LayerNorm):
            assert mod.eps == cfg["ln_eps"]
            mod.weight.copy_(1.0 + 0.1 * torch.randn_like(mod.weight))
            mod.bias.copy_(0.1 * torch.randn_like(mod.bias))
            ln_params.update({id(mod.weight), id(mod.bias)})
    for name, p in model.named_parameters():
        if id(p) in ln_params:
            continue
        if name == "class_embedding":
            p.copy_(torch.randn_like(p))
        elif name == "positional_embedding":
            p.copy_(0.5 * torch.randn_like(p))
        elif name == "proj":
            p.copy_(torch.randn_like(p) / D ** 0.5)
        elif name.endswith("bias"):
            p.copy_(0.1 * torch.randn_like(p))
        elif name.endswith("weight"):
            fan_in = p[0].numel()  # [out, in] linear, [out, 3, k, k] conv
            p.copy_(torch.randn_like(p) / fan_in ** 0.5)
            if name.endswith("attn.in_proj_weight"):
                # q and k rows 1.5x: attention logits of std ~2, so the softmax is neither
                # uniform nor one-hot.
                p[: 2 * D] *= 1.5
        else:
            raise KeyError(f"no randomisation rule for parameter {name}")


def _batch_first(x: torch.Tensor, batch: int, tokens: int) -> torch.Tensor:
    """Block outputs are [N, L, D] in current open_clip, [L, N, D] in old versions (2.20)."""
    if x.shape[0] == batch and x.shape[1] == tokens:
        return x
    assert x.shape[0] == tokens and x.shape[1] == batch, x.shape
    return x.permute(1, 0, 2)


@torch.no_grad()
def run_upstream(model: VisionTransformer, x: torch.Tensor) -> dict:
    """Run open_clip's own forward and capture every stage with forward hooks."""
    B = x.shape[0]
    L = model.positional_embedding.shape[0]
    cap = {}
    hooks = [
        model.conv1.register_forward_hook(lambda m, i, o: cap.__setitem__("conv1", o)),
        model.ln_pre.register_forward_hook(lambda m, i, o: cap.__setitem__("ln_pre", o)),
        model.transformer.register_forward_hook(lambda m, i, o: cap.__setitem__("transformer", o)),
    ]
    for n, blk in enumerate(model.transformer.resblocks):
        hooks.append(blk.register_forward_hook(
            lambda m, i, o, n=n: cap.__setitem__(f"block.{n}", o)))
    try:
        pooled, tokens = model(x)
    finally:
        for h in hooks:
            h.remove()
    conv = cap["conv1"]  # [B, D, g, g]
    out = {
        "patch_embed": conv.reshape(B, conv.shape[1], -1).permute(0, 2, 1),
        "ln_pre": _batch_first(cap["ln_pre"], B, L),
    }
    for n in range(len(model.transformer.resblocks)):
        out[f"block.{n}"] = _batch_first(cap[f"block.{n}"], B, L)
    last = _batch_first(cap["transformer"], B, L)
    out["vit_tokens"] = last[:, 1:]
    out["_forward_tokens"] = tokens  # the public output (after ln_post in this open_clip)
    out["_transformer_out"] = last
    return {k: v.contiguous() for k, v in out.items()}


@torch.no_grad()
def run_by_hand(model: VisionTransformer, x: torch.Tensor) -> dict:
    """The same path run submodule by submodule (conv1 -> flatten -> class token -> + pos ->
    ln_pre -> blocks), without VisionTransformer.forward."""
    B = x.shape[0]
    out = {}
    t = model.conv1(x)
    t = t.reshape(B, t.shape[1], -1).permute(0, 2, 1)
    out["patch_embed"] = t
    cls = model.class_embedding.reshape(1, 1, -1).expand(B, -1, -1)
    t = torch.cat([cls, t], dim=1) + model.positional_embedding
    t = model.ln_pre(t)
    out["ln_pre"] = t
    batch_first = getattr(model.transformer, "batch_first", True)
    for n, blk in enumerate(model.transformer.resblocks):
        t = blk(t) if batch_first else blk(t.permute(1, 0, 2)).permute(1, 0, 2)
        out[f"block.{n}"] = t
    out["vit_tokens"] = t[:, 1:]
    return out


def run_float64_spec(sd: dict, cfg: dict, x: torch.Tensor) -> dict:
    """docs/model.md §2 written out from the formulas, in float64, reading only the state dict."""
    sd = {k: v.double() for k, v in sd.items()}
    x = x.double()
    B, D, p, H = x.shape[0], cfg["width"], cfg["patch_size"], cfg["heads"]
    hd, eps = D // H, cfg["ln_eps"]
    g = cfg["image_size"] // p

    def ln(t, pre):
        mu = t.mean(-1, keepdim=True)
        var = ((t - mu) ** 2).mean(-1, keepdim=True)
        return (t - mu) / torch.sqrt(var + eps) * sd[pre + ".weight"] + sd[pre + ".bias"]

    def lin(t, pre):
        return t @ sd[pre + ".weight"].T + sd[pre + ".bias"]

    out = {}
    # Patches in row-major grid order, each flattened as (channel, ky, kx) like conv1.weight.
    patches = x.reshape(B, 3, g, p, g, p).permute(0, 2, 4, 1, 3, 5).reshape(B, g * g, 3 * p * p)
    t = patches @ sd["conv1.weight"].reshape(D, -1).T
    out["patch_embed"] = t
    t = torch.cat([sd["class_embedding"].expand(B, 1, D), t], 1) + sd["positional_embedding"]
    t = ln(t, "ln_pre")
    out["ln_pre"] = t
    L = t.shape[1]
    for n in range(cfg["layers"]):
        pre = f"transformer.resblocks.{n}."
        h = ln(t, pre + "ln_1")
        qkv = h @ sd[pre + "attn.in_proj_weight"].T + sd[pre + "attn.in_proj_bias"]
        q, k, v = (z.reshape(B, L, H, hd).transpose(1, 2) for z in qkv.split(D, -1))
        a = (q @ k.transpose(-1, -2)) / hd ** 0.5
        a = torch.softmax(a, -1)
        o = (a @ v).transpose(1, 2).reshape(B, L, D)
        t = t + lin(o, pre + "attn.out_proj")
        h = lin(ln(t, pre + "ln_2"), pre + "mlp.c_fc")
        h = h * torch.sigmoid(1.702 * h)  # QuickGELU
        t = t + lin(h, pre + "mlp.c_proj")
        out[f"block.{n}"] = t
    out["vit_tokens"] = t[:, 1:]
    return out


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double(), b.double()
    return float((a - b).abs().max() / b.abs().max())


# --------------------------------------------------------------------------------------------
def versions() -> str:
    return (f"{SCRIPT_NAME}; torch {torch.__version__}; open_clip {open_clip.__version__}; "
            f"Pillow {PIL.__version__}; numpy {np.__version__}")


def make_vit_fixture(seed: int, path: Path) -> dict:
    cfg = TINY
    S = cfg["image_size"]
    rs = np.random.RandomState(seed)
    rgb_static = natural_image(rs, 200, 200)
    rgb_gripper = natural_image(rs, 84, 84)

    # docs/model.md §1.
    resized = np.stack([pil_resize(rgb_static, S, S), pil_resize(rgb_gripper, S, S)])
    x = torch.stack([normalize(r, cfg["mean"], cfg["std"]) for r in resized])

    # Tie the preprocessing to open_clip's own eval transform (Resize BICUBIC, CenterCrop,
    # ToTensor, Normalize).
    tf = open_clip.image_transform(S, is_train=False, mean=cfg["mean"], std=cfg["std"])
    for i, img in enumerate((rgb_static, rgb_gripper)):
        ref = tf(Image.fromarray(img, mode="RGB"))
        assert torch.equal(ref, x[i]), f"preprocessing differs from open_clip.image_transform ({i})"

    model = build_vit(cfg, seed)
    ups = run_upstream(model, x)
    hand = run_by_hand(model, x)
    sd = model.state_dict()
    f64 = run_float64_spec(sd, cfg, x)

    stages = ["patch_embed", "ln_pre"] + [f"block.{n}" for n in range(cfg["layers"])] + ["vit_tokens"]
    print(f"checks (relative error max|a-b|/max|b|):")
    for s in stages:
        torch.testing.assert_close(hand[s], ups[s], rtol=1e-6, atol=1e-6)
        e64 = rel_err(ups[s], f64[s])
        print(f"  {s:12s} hand-run vs forward {rel_err(hand[s], ups[s]):.1e}   "
              f"fp32 forward vs float64 docs/model.md formulas {e64:.1e}")
        assert e64 < 1e-5, f"{s}: open_clip differs from the docs/model.md formulas ({e64})"
    # The public output of this open_clip is ln_post(tokens) (2.20: the tokens themselves).
    fwd = ups["_forward_tokens"]
    post = model.ln_post(ups["_transformer_out"])[:, 1:]
    ok_post = torch.allclose(fwd, post, rtol=1e-6, atol=1e-6)
    ok_raw = torch.allclose(fwd, ups["vit_tokens"], rtol=1e-6, atol=1e-6)
    assert ok_post or ok_raw, "forward()'s tokens match neither the tokens nor ln_post(tokens)"
    print(f"  forward(output_tokens=True) returns tokens "
          f"{'after ln_post (taken before it here)' if ok_post else 'before ln_post'}")
    for s in stages:
        a = ups[s]
        print(f"  {s:12s} max|x| {float(a.abs().max()):7.3f}  std {float(a.std()):6.3f}")

    tensors = {WEIGHT_PREFIX + k: v.detach().contiguous().numpy() for k, v in sd.items()}
    tensors["input.rgb_static"] = rgb_static
    tensors["input.rgb_gripper"] = rgb_gripper
    tensors["expected.resized"] = resized
    tensors["expected.normalized"] = x.contiguous().numpy()
    for s in stages:
        tensors[f"expected.{s}"] = ups[s].numpy()
    meta = {
        "robouniview.format": "fixture",
        "robouniview.version": "1",
        "robouniview.config": json.dumps({"vision": cfg}),
        "robouniview.seed": str(seed),
        "robouniview.generator": versions(),
    }
    save_safetensors(tensors, path, meta)
    return tensors


def make_resize_fixture(seed: int, path: Path) -> dict:
    # name: (input H, input W, output H', output W')
    cases = {
        "static200": (200, 200, 224, 224),
        "gripper84": (84, 84, 224, 224),
        "nonsquare": (77, 123, 224, 224),       # W 123 -> 224, H 77 -> 224: different scales
        "down": (200, 200, 56, 56),             # the tiny configuration's downsampling
        "nonsquare_down": (97, 150, 31, 40),    # W 150 -> 40, H 97 -> 31
        "mixed": (50, 300, 130, 100),           # W shrinks (300 -> 100), H grows (50 -> 130)
    }
    rs = np.random.RandomState(seed + 1000)
    tensors = {}
    for name, (h, w, oh, ow) in cases.items():
        img = hard_image(rs, h, w)
        tensors[f"resize.{name}.input"] = img
        tensors[f"resize.{name}.output"] = pil_resize(img, ow, oh)
    meta = {
        "robouniview.format": "fixture",
        "robouniview.version": "1",
        "robouniview.seed": str(seed),
        "robouniview.generator": versions(),
    }
    save_safetensors(tensors, path, meta)
    return tensors


# --------------------------------------------------------------------------------------------
# UVFormer, PETR and perceiver (docs/model.md §3-§5): uvformer_tiny*.safetensors
# --------------------------------------------------------------------------------------------
# Tiny configuration of the stages after the ViT (docs/weights.md). C = vision.width and the
# value maps are G x G, G = image_size / patch_size (4 here, 16 in the paper).
UV_TINY = {"layers": 2, "heads": 4, "points": 4, "z_anchors": 5, "grid": [20, 20],
           "pc_range": [-0.5, -0.5, 0.3, 0.5, 0.5, 0.8], "voxel": [0.05, 0.05, 0.1]}
PETR_TINY = {"depths": [0.05, 0.1, 0.15, 0.2], "range": [-0.2, -0.2, -0.05, 0.2, 0.2, 0.3], "hidden": 256}
PERCEIVER_TINY = {"layers": 2, "heads": 2, "dim_head": 32, "latents": 64, "ff_mult": 4}
CAMERAS = {"static": {"width": 200, "height": 200}, "gripper": {"width": 84, "height": 84}}
CAM_NAMES = ("static", "gripper")  # the authors' cam_trained order: level l = z * 2 + cam

# CALVIN camera poses (pybullet computeViewMatrix(eye, target, up) form).
# "seen": CALVIN's static camera (calvin_env conf/cameras/static.yaml: fov 10, 200 x 200) and a
# gripper camera (fov 75, 84 x 84) 0.62 m above the table plane z = 0, looking down and ahead,
# inside the unified-view volume: part of the grid lies behind it, part outside its image.
# "unseen": the static camera of the authors' multi-camera data generator
# (robouniview/generate_data/generate_data_multi.py cam_config: look_from
# [-2.87, 1.17, 4.56]) with fov 12 (their generator draws fov from [10, 13)), and another
# gripper pose.
SCENES = {
    "seen": {
        "static": {"eye": [2.871459009488717, -2.166602199425597, 2.555159848480571],
                   "target": [-0.026242351159453392, -0.0302329882979393, 0.3920000493526459],
                   "up": [0.4041403970338857, 0.22629790978217404, 0.8862616969685161], "fov": 10.0},
        "gripper": {"eye": [0.06, -0.14, 0.62], "target": [0.36, 0.06, -0.31],
                    "up": [1.0, 0.1, 0.3], "fov": 75.0},
    },
    "unseen": {
        "static": {"eye": [-2.871459009488717, 1.1666602199425595, 4.555159848480571],
                   "target": [-0.02262423511594534, -0.0302329882979393, 0.3920000493526459],
                   "up": [0.4041403970338857, 0.22629790978217404, 0.8862616969685161], "fov": 12.0},
        "gripper": {"eye": [-0.22, 0.18, 0.5], "target": [0.38, -0.12, -0.25],
                    "up": [0.2, 1.0, 0.4], "fov": 75.0},
    },
}


def scene_cameras(scene: dict) -> list:
    """CALVIN calibration as the authors' evaluation builds it (eval_utils.py ModelWrapper.step):
    the view matrix, E and K per camera."""
    cams = []
    for name in CAM_NAMES:
        s, size = scene[name], CAMERAS[name]
        vm = camera.look_at_view_matrix(s["eye"], s["target"], s["up"])
        cams.append({"name": name, "view_matrix": vm, "fov": s["fov"],
                     "E": camera.extrinsic_from_view_matrix(vm),
                     "K": camera.intrinsic_from_fov(s["fov"], size["height"]),
                     "width": size["width"], "height": size["height"]})
    return cams


@torch.no_grad()
def randomize_fusion_(model: "VisionFusion", gen: torch.Generator, uv: dict) -> None:
    """Random values of a sensible scale for every parameter (no weight trivially 0 or 1):
    LayerNorm 1 + 0.1 N / 0.1 N, matrices N/sqrt(fan_in), biases 0.1 N, embeddings N(0, 1).
    sampling_offsets: bias = half of Deformable-DETR's initial pattern (head h points along angle
    2 pi h / heads, point p at (p + 1) / 2 cells) + 0.2 N, weight 0.4 N/sqrt(fan_in): offsets of
    0.5 to 3 cells that depend on the query, so that on the tiny 4 x 4 maps most samples of a
    valid level still fall inside the map. attention_weights bias 0.5 N. Perceiver to_q and the
    k half of to_kv x1.5 (attention logits of std ~2). MSDeformAttn output_proj x2."""
    rn = lambda p: torch.randn(p.shape, generator=gen, dtype=p.dtype)  # noqa: E731
    lns = {id(m.weight) for m in model.modules() if isinstance(m, nn.LayerNorm)}
    lnb = {id(m.bias) for m in model.modules() if isinstance(m, nn.LayerNorm)}
    heads, points, levels = uv["heads"], uv["points"], 2 * uv["z_anchors"]
    for name, p in model.named_parameters():
        if id(p) in lns:
            p.copy_(1.0 + 0.1 * rn(p))
        elif id(p) in lnb:
            p.copy_(0.1 * rn(p))
        elif name.endswith("sampling_offsets.bias"):
            th = torch.arange(heads, dtype=torch.float64) * (2.0 * math.pi / heads)
            g = torch.stack([th.cos(), th.sin()], -1)
            g = (g / g.abs().max(-1, keepdim=True)[0]).view(heads, 1, 1, 2).repeat(1, levels, points, 1)
            g = g * torch.arange(1, points + 1, dtype=torch.float64).view(1, 1, points, 1)
            p.copy_(0.5 * g.reshape(-1).float() + 0.2 * rn(p))
        elif name.endswith("sampling_offsets.weight"):
            p.copy_(0.4 * rn(p) / p.shape[1] ** 0.5)
        elif name.endswith("attention_weights.bias"):
            p.copy_(0.5 * rn(p))
        elif name in ("uvformer.query_embed.weight", "uvformer.cam_level_embed",
                      "uvformer.feat_level_embed", "perceiver.latents"):
            p.copy_(rn(p))
        elif name.endswith("bias"):
            p.copy_(0.1 * rn(p))
        elif name.endswith("weight"):
            fan_in = p[0].numel()  # [out, in] linear, [out, in, 1, 1] conv
            p.copy_(rn(p) / fan_in ** 0.5)
            if name.endswith("cross_attn.output_proj.weight"):
                p.mul_(2.0)  # the sampled values' share of tgt stands out more
            elif name.endswith(".0.to_q.weight"):
                p.mul_(1.5)
            elif name.endswith(".0.to_kv.weight"):
                p[: p.shape[0] // 2] *= 1.5
        else:
            raise KeyError(f"no randomisation rule for parameter {name}")


def authors_reference_points(cams, uv_grid, use_cv2: bool):
    """DeformableTransformer.generate_reference_points + the -99 / valid_weight lines of
    DeformableTransformer.forward (robouniview/models/transformers/uvformer.py), verbatim but for
    the calib dict, with one input feature level. Float32 reference points, as the model uses."""
    uv_x, uv_y, uv_z = uv_grid.shape[:3]
    num_cams, num_input_feat, num_queries = len(cams), 1, uv_x * uv_y
    reference_points, reference_points_valid = [], []
    for h in range(uv_z):
        multifeat_points, multifeat_points_valid = [], []
        for f in range(num_input_feat):
            cam_points, cam_points_valid = [], []
            for cam in cams:
                img_h, img_w = cam["height"], cam["width"]
                if use_cv2:
                    dist_cam_pt, valid, _ = camera.project_grid_image_cv2(
                        uv_grid, cam["K"], cam["E"], np.zeros(8), img_h, img_w)
                else:
                    pr = camera.project_grid_image(uv_grid, cam["K"], cam["E"], img_h, img_w)
                    dist_cam_pt, valid = pr["pix"], pr["valid"].astype(int)
                dist_cam_pt = dist_cam_pt.astype(float)
                dist_cam_pt[..., 0] = dist_cam_pt[..., 0] / img_w
                dist_cam_pt[..., 1] = dist_cam_pt[..., 1] / img_h
                dist_cam_pt_h = dist_cam_pt[:, :, h, :]
                valid = valid[:, :, :, None]
                valid_h = valid[:, :, h, :]
                cam_points.append(dist_cam_pt_h[:, :, None])
                cam_points_valid.append(valid_h[:, :, None])
            cam_points = np.concatenate(cam_points, axis=2)
            cam_points_valid = np.concatenate(cam_points_valid, axis=2).repeat(2, axis=3)
            multifeat_points.append(cam_points)
            multifeat_points_valid.append(cam_points_valid)
        reference_points.append(np.concatenate(multifeat_points, axis=2))
        reference_points_valid.append(np.concatenate(multifeat_points_valid, axis=2))
    L = num_cams * num_input_feat * uv_z
    reference_points = np.concatenate(reference_points, axis=2)
    reference_points = reference_points.transpose((2, 3, 0, 1)).reshape((L, 2, num_queries)).transpose((2, 0, 1))
    reference_points_valid = np.concatenate(reference_points_valid, axis=2)
    reference_points_valid = reference_points_valid.transpose((2, 3, 0, 1)).reshape(
        (L, 2, num_queries)).transpose((2, 0, 1))
    reference_points = torch.from_numpy(reference_points).float()
    reference_points_valid = torch.from_numpy(reference_points_valid).bool()
    valid_weight = reference_points_valid[:, :, 0].sum(axis=1)
    valid_weight = torch.clamp(valid_weight, min=1)[:, None]
    reference_points[~reference_points_valid] = -99
    return reference_points, reference_points_valid[:, :, 0], valid_weight


def roundtrip_cases(cam: dict) -> np.ndarray:
    """Points for the OpenCV round-trip check: every integer pixel coordinate 0..W on the
    diagonal, the same +-1 ulp, and 64 random points in and around the image. [N, 2]."""
    W = cam["width"]
    k = np.arange(W + 1, dtype=np.float64)
    base = np.concatenate([k, np.nextafter(k, np.inf), np.nextafter(k, -np.inf)])
    rs = np.random.RandomState(W)
    rnd = rs.uniform(-0.25 * W, 1.25 * W, size=(64, 2))
    return np.concatenate([np.stack([base, base[::-1]], 1), rnd])


def make_uvformer_fixture(seed: int, path: Path, vit_tensors: dict, scene_name: str) -> dict:
    cfg_v = TINY
    C = cfg_v["width"]
    G = cfg_v["image_size"] // cfg_v["patch_size"]
    uv, pe_cfg, pr_cfg = UV_TINY, PETR_TINY, PERCEIVER_TINY
    print(f"\n== {path.name}: scene '{scene_name}'")
    cams = scene_cameras(SCENES[scene_name])

    # ---- docs/model.md §3: reference points ----------------------------------------------
    uv_grid = camera.create_uv_grid(camera.uv_range_from_pc_range(uv["pc_range"]), uv["voxel"])
    assert list(uv_grid.shape[:3]) == uv["grid"] + [uv["z_anchors"]], uv_grid.shape
    rp = camera.reference_points(cams, uv_grid)
    ref, valid, vw = rp["ref"], rp["valid"], rp["valid_weight"]
    Q, L = valid.shape
    behind = np.stack([p["behind"] for p in rp["proj"]], -1).reshape(Q, L)  # [X,Y,Z,cam] order
    # (1) the authors' generate_reference_points with the real OpenCV calls (numpy written-out
    # arithmetic when OpenCV is missing): identical float32 points, validity and weights.
    ref_a, valid_a, vw_a = authors_reference_points(cams, uv_grid, use_cv2=HAVE_CV2)
    assert torch.equal(ref_a, torch.from_numpy(ref).float()), "reference points differ from the authors' code"
    assert torch.equal(valid_a, torch.from_numpy(valid)) and torch.equal(vw_a[:, 0], torch.from_numpy(vw))
    # (2) OpenCV's round trips bit for bit on the projected points and on boundary cases.
    if HAVE_CV2:
        for cam, pr in zip(cams, rp["proj"]):
            _, _, raw = camera.project_grid_image_cv2(uv_grid, cam["K"], cam["E"], np.zeros(8),
                                                      cam["height"], cam["width"])
            fin = np.isfinite(pr["uv_rt"])
            assert np.array_equal(raw[fin], pr["uv_rt"][fin]), "projectPoints round trip differs"
    # (3) an independent scalar float64 evaluation of docs/model.md §3.
    ref_s, valid_s, behind_s, margin = spec64.reference_points_scalar(cams, uv["pc_range"], uv["voxel"])
    assert np.array_equal(valid_s, valid) and np.array_equal(behind_s, behind)
    assert np.array_equal(ref_s, ref), "scalar float64 reference points differ"
    assert margin > 1e-9, f"a projected point lies within {margin} px of a decision boundary"
    n_valid, n_behind = int(valid.sum()), int(behind.sum())
    counts = {"valid": n_valid, "invalid": int(Q * L - n_valid), "behind": n_behind,
              "invalid_in_front": int(Q * L - n_valid - n_behind),
              "queries_without_valid_level": int((valid.sum(1) == 0).sum())}
    for c, cam in enumerate(cams):
        counts[f"{cam['name']}_valid"] = int(valid[:, c::2].sum())
        counts[f"{cam['name']}_behind"] = int(behind[:, c::2].sum())
    print(f"reference points: (query, level) pairs {counts}; smallest distance of a projected "
          f"point to a decision boundary {margin:.2e} px (checks: authors' code "
          f"{'with OpenCV ' + cv2.__version__ if HAVE_CV2 else 'without OpenCV'}, scalar float64)")

    # ---- docs/model.md §4-§5: the modules -----------------------------------------------
    torch.manual_seed(seed + 2000)
    model = VisionFusion(C, uv, pe_cfg, pr_cfg).eval()
    gen = torch.Generator().manual_seed(seed + 2000)
    randomize_fusion_(model, gen, uv)
    if model.perceiver_version is not None:  # the upstream class equals our einops-free copy
        mine = PerceiverResampler(dim=C, depth=pr_cfg["layers"], dim_head=pr_cfg["dim_head"],
                                  heads=pr_cfg["heads"], num_latents=pr_cfg["latents"],
                                  ff_mult=pr_cfg["ff_mult"])
        mine.load_state_dict(model.perceiver.state_dict())
        xx = torch.randn(1, 1, 1, 7, C, generator=torch.Generator().manual_seed(1))
        torch.testing.assert_close(mine(xx), model.perceiver(xx), rtol=1e-6, atol=1e-6)
    tokens = torch.from_numpy(vit_tensors["expected.vit_tokens"])
    ref32 = torch.from_numpy(ref).float()
    vw_t = torch.from_numpy(vw)
    # PETR's pose as the authors compute it: E_gripper @ inv(state_matrix), state_matrix = the
    # gripper extrinsic (eval_utils.py), rows 1 and 2 negated -> almost exactly the identity.
    Eg = torch.from_numpy(cams[1]["E"])
    rel = (Eg @ torch.linalg.inv(Eg)).numpy()
    assert np.abs(rel - np.eye(4)).max() < 1e-12
    vm_authors = camera.view_matrix_from_extrinsic(rel)
    vm_exact = camera.view_matrix_from_extrinsic(np.eye(4))
    Kg = cams[1]["K"]
    fov_g = SCENES[scene_name]["gripper"]["fov"]
    hw = (cams[1]["height"], cams[1]["width"])

    cap = {}
    hooks = []
    for n, layer in enumerate(model.uvformer.decoder.layers):
        hooks.append(layer.register_forward_hook(lambda m, i, o, n=n: cap.__setitem__(f"layer.{n}", o[0])))
        hooks.append(layer.norm2.register_forward_hook(lambda m, i, o, n=n: cap.__setitem__(f"layer.{n}.self", o[0])))
    with torch.no_grad():
        out = model(tokens[0], tokens[1], ref32, vw_t, vm_exact, hw, fov_g)
        out_a = model(tokens[0], tokens[1], ref32, vw_t, vm_authors, hw, fov_g)
    for h in hooks:
        h.remove()
    torch.testing.assert_close(out_a["petr_pe"], out["petr_pe"], rtol=1e-6, atol=1e-6)
    out.update({f"uvformer.{k}": v for k, v in cap.items()})

    # ---- float64 cross-check (docs/model.md formulas, state dict only) --------------------
    sd = {k: v.double() for k, v in model.state_dict().items()}
    t64 = tokens.double()
    u64 = spec64.uvformer(sd, uv, t64[0], t64[1], torch.from_numpy(ref.astype(np.float32)).double(),
                          vw_t.double(), C, G)
    coords64, pe64 = spec64.petr(sd, pe_cfg, Kg, hw[1], hw[0], G, C)
    g64 = t64[1] + pe64
    lat64 = spec64.perceiver(sd, pr_cfg, g64)
    f64 = {f"uvformer.{k}": v for k, v in u64.items() if k.startswith("layer")}
    f64.update({"uvformer.out": u64["out"], "sine_pos": u64["sine_pos"], "uv_tokens": u64["uv_tokens"],
                "petr_coords": coords64, "petr_pe": pe64, "gripper_tokens": g64,
                "perceiver": lat64, "media": torch.cat([u64["uv_tokens"], lat64], 0)})
    out["petr_coords"] = out["petr_coords"].reshape(out["petr_coords"].shape[0], -1).T  # [G*G, 12]
    print("checks (relative error max|a-b|/max|b|), fp32 modules vs float64 docs/model.md formulas:")
    for k in f64:
        e = rel_err(out[k], f64[k])
        a = out[k]
        print(f"  {k:22s} {e:.1e}   max|x| {float(a.abs().max()):7.3f}  std {float(a.std()):6.3f}")
        assert e < 2e-5, f"{k}: the modules differ from the docs/model.md formulas ({e})"
    # Sampling offsets of a few cells: report their size (valid levels only).
    so = model.uvformer.decoder.layers[0].cross_attn.last["sampling_locations"][0]  # [Q, h, L, P, 2]
    off_cells = ((so - ref32[:, None, :, None, :]) * G).norm(dim=-1)                 # [Q, h, L, P]
    sel = off_cells[torch.from_numpy(valid)[:, None, :, None].expand_as(off_cells)]
    hw_im = so * G - 0.5
    inside = ((hw_im > -1) & (hw_im < G)).all(-1)[torch.from_numpy(valid)[:, None, :, None].expand_as(off_cells)]
    print(f"  layer-0 sampling offsets at valid levels: median {float(sel.median()):.2f} cells, "
          f"90th percentile {float(sel.quantile(0.9)):.2f}, max {float(sel.max()):.2f}; "
          f"{float(inside.float().mean()) * 100:.0f}% of these samples inside the map")

    # Would the fixture catch typical mistakes? Each variant must miss by far more than the
    # tolerance (1e-4).
    ref_raw = np.full_like(ref, -99.0)  # no truncation to whole pixels
    for c, (cam, pr) in enumerate(zip(cams, rp["proj"])):
        raw = pr["uv_rt"].reshape(Q, -1, 2) / np.array([cam["width"], cam["height"]])
        ref_raw[:, c::2] = np.where(valid[:, c::2, None], raw, -99.0)
    variants = {
        "no truncation": dict(ref=torch.from_numpy(ref_raw.astype(np.float32)).double()),
        "camera levels swapped": dict(mutate="swap_cams"),
        "no half-pixel offset": dict(mutate="no_half_pixel"),
        "cosFormer angle pi*i/m": dict(mutate="cos_pi_over_m"),
        "no cosFormer re-weighting": dict(mutate="no_cos"),
    }
    base_ref = torch.from_numpy(ref.astype(np.float32)).double()
    msg = []
    for vname, kw in variants.items():
        m64 = spec64.uvformer(sd, uv, t64[0], t64[1], kw.get("ref", base_ref), vw_t.double(), C, G,
                              mutate=kw.get("mutate"))
        e = rel_err(m64["out"], out["uvformer.out"])
        msg.append(f"{vname} {e:.1e}")
        assert e > 1e-3, f"the fixture does not catch '{vname}' ({e})"
    print("  mistakes the fixture catches (relative error of expected.uvformer.out): " + ", ".join(msg))

    # ---- the file -------------------------------------------------------------------------
    tensors = dict(vit_tensors)  # ViT weights, images and ViT stages, as in vit_tiny
    for k, v in model.state_dict().items():
        tensors[k] = v.detach().contiguous().numpy()
    for cam in cams:
        n = cam["name"]
        tensors[f"input.calib.{n}.extrinsic"] = cam["E"]
        tensors[f"input.calib.{n}.intrinsic"] = cam["K"]
        tensors[f"input.calib.{n}.view_matrix"] = cam["view_matrix"]
        tensors[f"input.calib.{n}.fov"] = np.array([cam["fov"]], np.float64)
    for cam, pr in zip(cams, rp["proj"]):
        n = cam["name"]
        X, Y, Z = uv_grid.shape[:3]
        tensors[f"expected.cam.{n}.depth"] = np.ascontiguousarray(pr["p"][..., 2].reshape(X * Y, Z))
        tensors[f"expected.cam.{n}.uv"] = np.ascontiguousarray(pr["uv"].reshape(X * Y, Z, 2))
        tensors[f"expected.cam.{n}.uv_roundtrip"] = np.ascontiguousarray(pr["uv_rt"].reshape(X * Y, Z, 2))
        pts = roundtrip_cases(cam)
        ur, vr = camera.project_roundtrip(pts[:, 0], pts[:, 1], cam["K"])
        rt = np.stack([ur, vr], 1)
        b = np.array(camera.undistort_bounds(cam["K"], cam["width"]))
        if HAVE_CV2:
            p = pts.reshape(-1, 1, 2).copy()
            p[:, :, 0] = (p[:, :, 0] - cam["K"][0, 2]) / cam["K"][0, 0]
            p[:, :, 1] = (p[:, :, 1] - cam["K"][1, 2]) / cam["K"][1, 1]
            z = np.zeros(3, np.float32)
            got = np.squeeze(cv2.projectPoints(cv2.convertPointsToHomogeneous(p), z, z, cam["K"], np.zeros(8))[0])
            assert np.array_equal(got, rt), "projectPoints differs from fx*((u-cx)/fx)+cx"
            und = np.squeeze(cv2.undistortPoints(np.array([[[0.0, 0.0]], [[float(cam["width"]), 0.0]]]),
                                                 cam["K"], np.zeros(8), P=cam["K"]))[:, 0]
            assert np.array_equal(und, b), "undistortPoints differs from fx*((u-cx)*(1/fx))+cx"
        tensors[f"input.roundtrip.{n}.uv"] = pts
        tensors[f"expected.roundtrip.{n}.uv"] = rt
        tensors[f"expected.roundtrip.{n}.bounds"] = b
        changed = int((rt != pts).any(1).sum())
        k = np.arange(cam["width"] + 1, dtype=np.float64)
        low = int((camera.project_roundtrip(k, k, cam["K"])[0] < k).sum())
        print(f"  round trip {n}: {changed} of {len(pts)} cases change; {low} of the integers "
              f"0..{cam['width']} come back low (truncate to k - 1); bounds {float(b[0])!r}, {float(b[1])!r}")
    tensors["expected.ref_points"] = ref
    tensors["expected.valid"] = valid.astype(np.uint8)
    tensors["expected.behind"] = behind.astype(np.uint8)
    tensors["expected.valid_weight"] = vw.astype(np.float32)
    for k, v in out.items():
        tensors[f"expected.{k}"] = v.detach().contiguous().numpy()
    config = {"vision": cfg_v, "uvformer": uv, "petr": pe_cfg, "perceiver": pr_cfg, "cameras": CAMERAS}
    meta = {
        "robouniview.format": "fixture",
        "robouniview.version": "1",
        "robouniview.config": json.dumps(config),
        "robouniview.seed": str(seed),
        "robouniview.generator": versions() + (
            f"; opencv {cv2.__version__}" if HAVE_CV2 else "; opencv not installed") + (
            f"; open-flamingo {model.perceiver_version} PerceiverResampler" if model.perceiver_version
            else "; perceiver: robouniview_ref copy (open-flamingo not installed)") + f"; scene {scene_name}",
    }
    for k, v in tensors.items():
        assert np.all(np.isfinite(v)) if v.dtype != np.uint8 else True, k
    save_safetensors(tensors, path, meta)
    return tensors, counts


def summary(path: Path, tensors: dict) -> None:
    print(f"\n{path} ({path.stat().st_size / 1e6:.2f} MB, {len(tensors)} tensors)")
    for k in sorted(tensors):
        a = tensors[k]
        print(f"  {k:70s} {str(a.dtype):8s} {list(a.shape)}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="tests/fixtures",
                    help="output folder; a relative path is taken from the repository root")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if not out.is_absolute():
        out = REPO_ROOT / out

    # One thread and deterministic kernels: the same bytes on every run.
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)

    print(versions())
    vit_path, resize_path = out / "vit_tiny.safetensors", out / "resize.safetensors"
    vit = make_vit_fixture(args.seed, vit_path)
    rsz = make_resize_fixture(args.seed, resize_path)
    uv_paths = {"seen": out / "uvformer_tiny.safetensors", "unseen": out / "uvformer_tiny_unseen.safetensors"}
    uvs, counts = {}, {}
    for scene, p in uv_paths.items():
        uvs[scene], counts[scene] = make_uvformer_fixture(args.seed, p, vit, scene)
    summary(vit_path, vit)
    summary(resize_path, rsz)
    for scene, p in uv_paths.items():
        summary(p, uvs[scene])
    print()
    for scene, p in uv_paths.items():
        print(f"{p.name}: (query, level) pairs {counts[scene]}")
    total = sum(p.stat().st_size for p in [vit_path, resize_path, *uv_paths.values()])
    assert total < 20e6, total
    print(f"\ntotal {total / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
