#!/usr/bin/env python3
"""Write the occupancy-decoder fixture (docs/fixtures.md, "Occupancy decoder fixture").

    python reference/make_occupancy_fixture.py [--seed 0] [--out tests/fixtures/occupancy_tiny.safetensors]

The module is ``robouniview_ref.occ_head.OccupancyHead``: the authors' ``Upsample2d_3d`` and
``Decoder_3d`` (``robouniview/models/occ_head.py``) layer for layer, in a tiny configuration
(in_channels 64 = the tiny ViT width, 8 channels, z 4, 4 output channels; the paper's is
1024, 128, 10, 4). BatchNorm runs in eval mode with seeded non-trivial running statistics and
affine parameters, so a port that folds BatchNorm into the convolutions is really tested.

The input is the tiny UVFormer's output before the alignment layer, ``expected.uvformer.out``
of ``tests/fixtures/uvformer_tiny.safetensors`` ([Q, C], q = i * Y + j), reshaped as the
authors do (``hs.permute(0, 2, 1).reshape(B, C, X, Y)``).

Checks before writing (all must pass):
* an independent float64 evaluation with BatchNorm folded into the convolutions
  (``F.conv3d`` / ``F.max_pool3d`` / ``F.interpolate`` on the state dict only) agrees with
  every stored float32 stage (relative error < 1e-5);
* typical porting mistakes move the output by a relative error above 1e-2: trilinear with
  align_corners=False, BatchNorm with batch statistics, the (C Z) split read as (Z C), the
  skip of ``Conv3d_3`` left out.

Byte-reproducible: the same seed and library versions give the same bytes.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open

sys.path.insert(0, str(Path(__file__).resolve().parent))
import make_fixtures as mf  # noqa: E402
from robouniview_ref.occ_head import OccupancyHead  # noqa: E402

SCRIPT_NAME = "reference/make_occupancy_fixture.py"
OCC_TINY = {"in_channels": 64, "channels": 8, "z": 4, "out_channels": 4}
STAGES = ["up2d_3d", "conv3d_1", "maxpool", "conv3d_2", "skip", "unified_3d",
          "decoder.conv3d_1", "decoder.conv3d_2"]


def randomize_(head: OccupancyHead, gen: torch.Generator) -> None:
    """Convolutions keep PyTorch's default init (drawn from `gen`); every BatchNorm gets running
    statistics and affine parameters away from the identity."""
    for m in head.modules():
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Conv3d)):
            fan_in = m.weight[0].numel()
            with torch.no_grad():
                m.weight.uniform_(-1.0, 1.0, generator=gen).mul_((3.0 / fan_in) ** 0.5)
        if isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            n = m.num_features
            with torch.no_grad():
                m.running_mean.copy_(torch.randn(n, generator=gen) * 0.2)
                m.running_var.copy_(torch.rand(n, generator=gen) + 0.5)
                m.weight.copy_(torch.rand(n, generator=gen) + 0.5)
                m.bias.copy_(torch.randn(n, generator=gen) * 0.2)


def folded(sd: dict, conv: str, bn) -> tuple:
    """A conv weight with the following BatchNorm folded in (float64): w * g / sqrt(v + eps),
    b = beta - mean * g / sqrt(v + eps)."""
    w = sd[f"{conv}.weight"].double()
    if bn is None:
        return w, torch.zeros(w.shape[0], dtype=torch.float64)
    g = sd[f"{bn}.weight"].double() / torch.sqrt(sd[f"{bn}.running_var"].double() + 1e-5)
    b = sd[f"{bn}.bias"].double() - sd[f"{bn}.running_mean"].double() * g
    return w * g.reshape(-1, *([1] * (w.dim() - 1))), b


def float64_spec(sd: dict, uv_feat: torch.Tensor, cfg: dict) -> dict:
    """The decoder from the state dict alone, in float64, BatchNorm folded."""
    def conv(x, conv_name, bn_name, relu=False):
        w, b = folded(sd, conv_name, bn_name)
        y = F.conv3d(x, w, b, padding=w.shape[-1] // 2)
        return torch.relu(y) if relu else y

    def up(x):
        return F.interpolate(x, scale_factor=2, mode="trilinear", align_corners=True)

    C, Z = cfg["channels"], cfg["z"]
    out = {}
    w, b = folded(sd, "Upsample2d_3d.Up2d_3d.0", "Upsample2d_3d.Up2d_3d.1")
    x = F.conv2d(uv_feat.double(), w, b)
    x1 = x.reshape(1, C, Z, *x.shape[-2:])
    out["up2d_3d"] = x1
    p = "Upsample2d_3d."
    x1 = conv(conv(x1, p + "Conv3d_1.0", p + "Conv3d_1.1", True), p + "Conv3d_1.3", p + "Conv3d_1.4")
    out["conv3d_1"] = x1
    x2 = F.max_pool3d(x1, 2, 2)
    out["maxpool"] = x2
    x2 = conv(x2, p + "Conv3d_2.0", p + "Conv3d_2.1", True)
    x2 = conv(x2, p + "Conv3d_2.3", p + "Conv3d_2.4", True)
    x2 = conv(x2, p + "Conv3d_2.6", p + "Conv3d_2.7")
    out["conv3d_2"] = x2
    x3 = up(x2) + x1
    out["skip"] = x3
    x4 = conv(conv(x3, p + "Conv3d_3.0", p + "Conv3d_3.1", True), p + "Conv3d_3.3", p + "Conv3d_3.4") + x3
    out["unified_3d"] = x4
    d = "occ_decoder."
    y1 = conv(conv(x4, d + "Conv3d_1.0", d + "Conv3d_1.1", True), d + "Conv3d_1.3", d + "Conv3d_1.4")
    out["decoder.conv3d_1"] = y1
    y2 = conv(conv(up(y1), d + "Conv3d_2.0", d + "Conv3d_2.1", True), d + "Conv3d_2.3", d + "Conv3d_2.4")
    out["decoder.conv3d_2"] = y2
    out["occupancy"] = conv(conv(up(y2), d + "Conv3d_3.0", d + "Conv3d_3.1", True), d + "Conv3d_3.3", None)
    return out


def mistakes(head: OccupancyHead, uv_feat: torch.Tensor, want: torch.Tensor) -> dict:
    """Relative error of the output under typical porting mistakes."""
    errs = {}
    for m in head.modules():
        if isinstance(m, torch.nn.Upsample):
            m.align_corners = False
    errs["align_corners=False"] = mf.rel_err(head(uv_feat), want)
    for m in head.modules():
        if isinstance(m, torch.nn.Upsample):
            m.align_corners = True
    head.train()
    with torch.no_grad():
        saved = {k: v.clone() for k, v in head.state_dict().items()}
        errs["BatchNorm batch statistics"] = mf.rel_err(head(uv_feat), want)
        head.load_state_dict(saved)
    head.eval()
    up = head.Upsample2d_3d
    x = up.Up2d_3d(uv_feat)
    b, _, h, w = x.shape
    x1 = x.reshape(b, up.z, up.out_channels, h, w).transpose(1, 2)  # (Z C) instead of (C Z)
    x1 = up.Conv3d_1(x1)
    x3 = up.Upsample(up.Conv3d_2(up.MaxPool3d_1(x1))) + x1
    errs["(C Z) read as (Z C)"] = mf.rel_err(head.occ_decoder(up.Conv3d_3(x3) + x3), want)
    x = up.Up2d_3d(uv_feat).reshape(b, up.out_channels, up.z, h, w)
    x1 = up.Conv3d_1(x)
    x3 = up.Upsample(up.Conv3d_2(up.MaxPool3d_1(x1))) + x1
    errs["no skip around Conv3d_3"] = mf.rel_err(head.occ_decoder(up.Conv3d_3(x3)), want)
    return errs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="tests/fixtures/occupancy_tiny.safetensors")
    ap.add_argument("--uvformer", default="tests/fixtures/uvformer_tiny.safetensors",
                    help="the fixture whose expected.uvformer.out is the input")
    args = ap.parse_args(argv)
    torch.manual_seed(args.seed)
    torch.use_deterministic_algorithms(True)
    out = Path(args.out) if Path(args.out).is_absolute() else mf.REPO_ROOT / args.out
    src = Path(args.uvformer) if Path(args.uvformer).is_absolute() else mf.REPO_ROOT / args.uvformer

    with safe_open(str(src), framework="numpy") as f:
        hs = torch.from_numpy(f.get_tensor("expected.uvformer.out").copy())
    X, Y = mf.UV_TINY["grid"]
    C = hs.shape[1]
    cfg = OCC_TINY
    assert C == cfg["in_channels"], (C, cfg)
    uv_feat = hs.T.contiguous().reshape(1, C, X, Y)  # hs.permute(0, 2, 1).reshape(B, C, X, Y)

    # Sub-seeds are tried in order until some voxels are occupied and some are not, so the
    # picture of the tiny model shows something (seed 0 takes sub-seed 7001).
    for sub in range(args.seed + 7000, args.seed + 7100):
        head = OccupancyHead(cfg["in_channels"], cfg["channels"], cfg["z"], cfg["out_channels"]).eval()
        randomize_(head, torch.Generator().manual_seed(sub))
        stages = {}
        with torch.no_grad():
            occ = head(uv_feat, stages)
        if 0.05 < float((occ[0, 0] > 0).float().mean()) < 0.6:
            break
    else:
        raise SystemExit("no sub-seed gave a partly occupied grid")
    stages["occupancy"] = occ
    Z = cfg["z"]
    assert occ.shape == (1, cfg["out_channels"], 4 * Z, 4 * X, 4 * Y), occ.shape

    sd = {k: v for k, v in head.state_dict().items() if not k.endswith("num_batches_tracked")}
    with torch.no_grad():
        ref = float64_spec(sd, uv_feat, cfg)
        errs = mistakes(head, uv_feat, occ)
    print(f"occupancy head (sub-seed {sub}): {sum(v.numel() for v in sd.values())} values in {len(sd)} tensors; "
          f"output {list(occ.shape[1:])}, {float((occ[0, 0] > 0).float().mean()):.2f} of voxels occupied")
    worst = 0.0
    for k, v in stages.items():
        e = mf.rel_err(v, ref[k])
        worst = max(worst, e)
        print(f"  {k:<18} {list(v.shape[1:])}  float64 folded-BN spec: rel {e:.2e}")
    assert worst < 1e-5, f"the float64 evaluation disagrees ({worst:.2e})"
    print("  mistakes the fixture catches (relative error of expected.occupancy): " +
          ", ".join(f"{k} {v:.2f}" for k, v in errs.items()))
    assert min(errs.values()) > 1e-2, errs

    tensors = {k: v.numpy().astype(np.float32) for k, v in sd.items()}
    tensors["input.occupancy.uv_feat"] = uv_feat[0].numpy().astype(np.float32)
    for k, v in stages.items():
        key = "expected.occupancy" if k == "occupancy" else f"expected.occupancy.{k}"
        tensors[key] = v[0].numpy().astype(np.float32)
    config = {"vision": mf.TINY, "uvformer": mf.UV_TINY}
    metadata = {
        "robouniview.format": "fixture",
        "robouniview.version": "1",
        "robouniview.config": json.dumps(config),
        "robouniview.seed": str(sub),
        "robouniview.generator": f"{SCRIPT_NAME}; torch {torch.__version__}; numpy {np.__version__}",
    }
    mf.save_safetensors(tensors, out, metadata)
    mf.summary(out, tensors)
    return 0


if __name__ == "__main__":
    sys.exit(main())
