#!/usr/bin/env python3
"""Run the engine's benchmark and the PyTorch one in the same session and print per-stage
ratios (engine ms / PyTorch ms; below 1 means the engine is faster).

    python reference/compare_bench.py --model paper --steps 3 --warmup 1
    python reference/compare_bench.py --matmul 257x1024x4096 --steps 30 --warmup 10

The two run one after the other (never at once: on a CPU adapter they share the cores).
Needs the reference venv for the PyTorch side and a release build of the engine.
"""
import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(cmd):
    print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT).stdout
    return json.loads(out.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="paper", choices=["paper", "tiny"])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--matmul", help="MxKxN: compare one matmul instead of the model")
    ap.add_argument("--engine", default=os.path.join(ROOT, "target", "release", "robouniview"))
    ap.add_argument("--python", default=sys.executable, help="the reference venv's python")
    a = ap.parse_args()

    common = ["--steps", str(a.steps), "--warmup", str(a.warmup), "--json"]
    if a.matmul:
        eng = run([a.engine, "bench", "--matmul", a.matmul] + common)
        ref = run([a.python, os.path.join(ROOT, "reference", "bench_torch.py"), "--matmul", a.matmul] + common)
        print(f"adapter: {eng['adapter']} ({eng['backend']}); PyTorch {ref.get('torch')} on {ref.get('threads')} threads")
        print(f"matmul {a.matmul}: engine {eng['gflops']:.1f} GFLOP/s, PyTorch {ref['gflops']:.1f} GFLOP/s, "
              f"ratio {eng['gflops'] / ref['gflops']:.3f}")
        return
    eng = run([a.engine, "bench", "--model", a.model] + common)
    ref = run([a.python, os.path.join(ROOT, "reference", "bench_torch.py"), "--model", a.model, "--stage", "all"] + common)
    print(f"adapter: {eng['adapter']} ({eng['backend']}, {eng['device_type']}); "
          f"PyTorch {ref.get('torch')} CPU, {ref.get('threads')} threads; model {a.model}")
    print(f"{'stage':<12} {'engine ms':>12} {'pytorch ms':>12} {'ratio':>8}")
    for name, e in eng["stages"].items():
        r = ref["stages"].get(name)
        if r is None:
            print(f"{name:<12} {e['median_ms']:>12.2f} {'-':>12} {'-':>8}")
            continue
        print(f"{name:<12} {e['median_ms']:>12.2f} {r['median_ms']:>12.2f} {e['median_ms'] / r['median_ms']:>8.2f}")
    if "peak_rss_mb" in eng:
        print(f"engine: weights {eng['weight_mb']:.0f} MB, peak RSS {eng['peak_rss_mb']:.0f} MB, load {eng['load_ms']:.0f} ms; "
              f"PyTorch peak RSS {ref.get('peak_rss_mb', float('nan')):.0f} MB")


if __name__ == "__main__":
    main()
