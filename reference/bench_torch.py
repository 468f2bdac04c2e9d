#!/usr/bin/env python3
"""PyTorch CPU baseline timings for the robouniview engine.

    python reference/bench_torch.py --stage vit [--steps 5] [--warmup 1] [--threads N] [--json]
    python reference/bench_torch.py --matmul 257x1024x4096 [--json]

``--stage vit`` times the paper-size CLIP ViT-L/14 vision tower (open_clip's
``VisionTransformer``: image 224, patch 14, width 1024, 24 layers, 16 heads, MLP 4096,
QuickGELU; random init, fp32, CPU, no_grad) on a batch of 2 images (static + gripper camera),
from the normalized images up to the last block's output tokens, before ``ln_post`` (SPEC
section 2). Building it allocates about 1.2 GB of weights.

``--matmul MxKxN`` times ``x[M,K] @ w[K,N]`` and reports GFLOP/s = 2*M*N*K / t (median).

With ``--json`` one JSON object is printed:
``{"framework": "pytorch", "torch": ..., "threads": n, "device": "cpu",
   "stages": {"vit": {"median_ms": .., "p90_ms": .., "steps": n}}, "gflops": float or null}``
(plus ``"matmul": {"shape": [M, K, N], "median_ms": ..}`` when --matmul is given).
"""

import argparse
import json
import statistics
import sys
import time

import numpy as np
import torch

PAPER_VISION = dict(image_size=224, patch_size=14, width=1024, layers=24, heads=16, mlp_dim=4096)


def percentile(xs, q):
    return float(np.percentile(np.asarray(xs, dtype=np.float64), q))


def time_it(fn, steps, warmup):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": statistics.median(times), "p90_ms": percentile(times, 90), "steps": steps}


def build_vit(cfg):
    from open_clip.transformer import QuickGELU, VisionTransformer

    torch.manual_seed(0)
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
    return model.eval()


@torch.no_grad()
def vit_tokens(model, x):
    """conv1 -> flatten -> class token -> + positions -> ln_pre -> blocks; tokens 1.. before
    ln_post (the same path reference/make_fixtures.py checks against open_clip's forward)."""
    B = x.shape[0]
    t = model.conv1(x)
    t = t.reshape(B, t.shape[1], -1).permute(0, 2, 1)
    cls = model.class_embedding.reshape(1, 1, -1).expand(B, -1, -1)
    t = model.ln_pre(torch.cat([cls, t], dim=1) + model.positional_embedding)
    if getattr(model.transformer, "batch_first", True):
        t = model.transformer(t)
    else:  # open_clip <= 2.2x runs the transformer sequence-first
        t = model.transformer(t.permute(1, 0, 2)).permute(1, 0, 2)
    return t[:, 1:]


def parse_mkn(s):
    try:
        m, k, n = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MxKxN, got {s!r}")
    return m, k, n


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stage", choices=["vit"], action="append", default=[],
                    help="stage to time (may be repeated)")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--matmul", type=parse_mkn, default=None, metavar="MxKxN")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if not args.stage and args.matmul is None:
        ap.error("nothing to do: give --stage vit and/or --matmul MxKxN")

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    log = (lambda *a: print(*a, file=sys.stderr)) if args.json else print

    result = {
        "framework": "pytorch",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "device": "cpu",
        "stages": {},
        "gflops": None,
    }

    if args.matmul is not None:
        m, k, n = args.matmul
        g = torch.Generator().manual_seed(0)
        x = torch.randn(m, k, generator=g)
        w = torch.randn(k, n, generator=g)
        with torch.no_grad():
            r = time_it(lambda: x @ w, args.steps, args.warmup)
        result["gflops"] = 2.0 * m * n * k / (r["median_ms"] * 1e-3) / 1e9
        result["matmul"] = {"shape": [m, k, n], "median_ms": r["median_ms"]}
        log(f"matmul [{m},{k}] @ [{k},{n}]: median {r['median_ms']:.2f} ms, "
            f"p90 {r['p90_ms']:.2f} ms -> {result['gflops']:.1f} GFLOP/s")

    if "vit" in args.stage:
        cfg = PAPER_VISION
        log(f"building ViT-L/14 (random init, {cfg}) ...")
        t0 = time.perf_counter()
        model = build_vit(cfg)
        log(f"  built in {time.perf_counter() - t0:.1f} s, "
            f"{sum(p.numel() for p in model.parameters()) / 1e6:.1f} M parameters")
        g = torch.Generator().manual_seed(0)
        S = cfg["image_size"]
        x = torch.randn(2, 3, S, S, generator=g)  # static + gripper, already normalized
        out = vit_tokens(model, x)
        assert out.shape == (2, (S // cfg["patch_size"]) ** 2, cfg["width"]), out.shape
        r = time_it(lambda: vit_tokens(model, x), args.steps, args.warmup)
        result["stages"]["vit"] = r
        log(f"vit (2 x 224x224 -> 2 x 256 x 1024 tokens): median {r['median_ms']:.1f} ms, "
            f"p90 {r['p90_ms']:.1f} ms over {r['steps']} steps ({result['threads']} threads)")

    if args.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
