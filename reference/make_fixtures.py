#!/usr/bin/env python3
"""Write the test fixtures of the robouniview engine (docs/fixtures.md).

    python reference/make_fixtures.py [--seed 0] [--out tests/fixtures]

Writes, under --out (relative paths are taken from the repository root):

* ``vit_tiny.safetensors``: a tiny CLIP vision tower (open_clip's own ``VisionTransformer``,
  image 56, patch 14, width 64, 2 layers, 4 heads, MLP 256, QuickGELU) with randomised
  weights under the authors' names (``vision_encoder.visual.*``), two camera images
  (``input.*``) and every intermediate stage of SPEC sections 1 and 2 (``expected.*``).
* ``resize.safetensors``: byte-exact cases of Pillow's bicubic resize (``resize.<name>.*``).

Everything is a function of ``--seed`` alone: running the script twice gives byte-identical
files (on the same machine and library versions; see reference/README.md).

The reference is tied to upstream code on purpose: the stage outputs are captured with forward
hooks while open_clip's ``VisionTransformer.forward`` runs, then checked against (1) the
submodules run by hand, (2) the model's public output (``ln_post`` of our tokens) and (3) an
independent float64 implementation of the formulas in SPEC section 2 that reads only the state
dict. Preprocessing is checked against open_clip's own ``image_transform``.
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

import open_clip
from open_clip.constants import OPENAI_DATASET_MEAN, OPENAI_DATASET_STD
from open_clip.transformer import QuickGELU, VisionTransformer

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
    """SPEC section 1: Pillow's uint8 bicubic resize. Note Pillow takes (width, height)."""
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
    """SPEC section 2 written out from the formulas, in float64, reading only the state dict."""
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

    # SPEC section 1.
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
              f"fp32 forward vs float64 SPEC formulas {e64:.1e}")
        assert e64 < 1e-5, f"{s}: open_clip differs from the SPEC formulas ({e64})"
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
    summary(vit_path, vit)
    summary(resize_path, rsz)
    total = vit_path.stat().st_size + resize_path.stat().st_size
    assert total < 20e6, total
    print(f"\ntotal {total / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
