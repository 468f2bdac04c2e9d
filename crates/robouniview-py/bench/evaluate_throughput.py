"""Throughput of `robouniview.calvin.evaluate` on this machine: chains per hour against the
worker count, with the tiny model and the tests' stand-in environment at a fixed per-step cost,
and the evaluator's own overhead per step (the worker's wall time minus the environment's and
the policy's: the harness loop, the oracle, the calibrations, the observation handling, the
pipes or the client) measured apart from both. Numbers and commands: docs/calvin.md.

    python crates/robouniview-py/bench/evaluate_throughput.py --workers 1,2,4 --chains 8 --ep-len 20 --step-cost-ms 20
    python crates/robouniview-py/bench/evaluate_throughput.py --server --workers 8 --chains 16 --ep-len 20
    ROBOUNIVIEW_BIN=target/release/robouniview (for --server)

Each configuration also checks that the per-chain results equal the first configuration's
(identical across worker counts), and says so.
"""

import argparse
import functools
import json
import os
import pathlib
import subprocess
import sys
import threading
import time

HERE = pathlib.Path(__file__).resolve().parent
REPO = HERE.parents[2]
sys.path.insert(0, str(HERE.parent / "tests"))


def start_server(binary, weights, max_batch, max_robots):
    proc = subprocess.Popen(
        [binary, "serve", "--weights", weights, "--host", "127.0.0.1", "--port", "0", "--max-batch", str(max_batch),
         "--max-robots", str(max_robots), "--batch-wait-ms", "2"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    for line in proc.stdout:
        if line.startswith("listening on ws://"):
            port = int(line.split()[2].rsplit(":", 1)[1])
            threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
            return proc, ("127.0.0.1", port)
    raise RuntimeError(f"the server exited ({proc.wait()})")


def main():
    import robouniview
    from robouniview.calvin.evaluate import chain_outcome, evaluate
    from standin_calvin import StandInHarness, make_standin_env

    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", default="1,2,4")
    ap.add_argument("--chains", type=int, default=8)
    ap.add_argument("--ep-len", type=int, default=20)
    ap.add_argument("--step-cost-ms", type=float, default=20.0, help="the stand-in environment's cost per step (slept)")
    ap.add_argument("--server", action="store_true", help="through `robouniview serve` (ROBOUNIVIEW_BIN) instead of the in-process policy")
    ap.add_argument("--max-batch", type=int, help="default: the worker count")
    ap.add_argument("--weights", default=str(REPO / "tests/fixtures/policy_tiny.safetensors"))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    counts = [int(w) for w in args.workers.split(",")]
    seqs = StandInHarness().sequences(args.chains)
    env_factory = functools.partial(make_standin_env, step_cost_s=args.step_cost_ms / 1e3)
    rows = []
    first = None
    for n in counts:
        mb = args.max_batch or n
        common = dict(env_factory=env_factory, harness_factory=StandInHarness, sequences=seqs, ep_len=args.ep_len, workers=n, progress=False)
        proc = None
        if args.server:
            binary = os.environ.get("ROBOUNIVIEW_BIN") or str(REPO / "target/release/robouniview")
            proc, addr = start_server(binary, args.weights, mb, max(n, 1))
            run = lambda: evaluate(server=addr, **common)  # noqa: E731
        else:
            policy = robouniview.Policy(args.weights, max_robots=n, max_batch=mb)
            run = lambda: evaluate(policy=policy, **common)  # noqa: E731
        try:
            t0 = time.perf_counter()
            s = run()
            wall = time.perf_counter() - t0
        finally:
            if proc is not None:
                proc.terminate()
                proc.wait(timeout=30)
        outcome = [chain_outcome(r) for r in s.results]
        first = first or outcome
        steps = sum(r["timing"]["steps"] for r in s.results)
        env_s = sum(r["timing"]["env_s"] for r in s.results)
        pol_s = sum(r["timing"]["policy_s"] for r in s.results)
        srv_s = sum(r["timing"]["server_s"] or 0.0 for r in s.results)
        loop_s = sum(r["timing"]["wall_s"] for r in s.results)
        cpu_s = sum(r["timing"]["cpu_s"] for r in s.results)
        env_cpu_s = sum(r["timing"]["env_cpu_s"] for r in s.results)
        pol_cpu_s = sum(r["timing"]["policy_cpu_s"] for r in s.results)
        row = {
            "workers": n,
            "max_batch": mb,
            "mode": "server" if args.server else "in-process",
            "chains": len(s.results),
            "steps": steps,
            "wall_s": round(wall, 2),
            "chains_per_hour": round(len(s.results) / wall * 3600, 1),
            "steps_per_s": round(steps / wall, 2),
            # Per step, in each worker: its environment, its policy round trip, the rest.
            "env_ms_per_step": round(env_s / steps * 1e3, 3),
            "policy_ms_per_step": round(pol_s / steps * 1e3, 3),
            "server_ms_per_step": round(srv_s / steps * 1e3, 3) if args.server else None,
            "evaluator_overhead_ms_per_step": round((loop_s - env_s - pol_s) / steps * 1e3, 3),
            # The same in the worker's CPU time (a busy machine stretches wall time): the harness
            # loop, oracle and calibrations; and the policy call's own CPU in the worker (the
            # client's encoding and decoding, or the pipe's pickling).
            "evaluator_cpu_ms_per_step": round((cpu_s - env_cpu_s - pol_cpu_s) / steps * 1e3, 3),
            "policy_call_cpu_ms_per_step": round(pol_cpu_s / steps * 1e3, 3),
            "identical_to_first": outcome == first,
            "avg_len": s.avg_len,
        }
        rows.append(row)
        if not args.json:
            print(json.dumps(row), flush=True)
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
