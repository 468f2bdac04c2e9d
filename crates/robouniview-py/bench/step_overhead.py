"""Per-step overhead of the Python binding over the Rust API.

Runs the tiny policy (or --weights) in the steady state (past the 12-step window, as
`robouniview bench` times it) and reports, per step, the wall-clock time of `Policy.step` seen
from Python, the runtime's own `latency_ms` (the Rust `Policy::step`) and their difference: the
binding's cost (argument conversion, an image copy when an image is strided, the Action). Also
times building both calibrations with `Camera.from_calvin`, which the CALVIN model does every
step. Compare the "rust step" line with `robouniview bench --model FILE`.

    python crates/robouniview-py/bench/step_overhead.py [--weights W] [--steps 200] [--json]
"""

import argparse
import json
import pathlib
import statistics
import time

import numpy as np

import robouniview

REPO = pathlib.Path(__file__).resolve().parents[3]


def percentiles(v):
    v = sorted(v)
    return statistics.median(v), v[min(len(v) - 1, int(0.9 * len(v)))]


def time_steps(policy, args, steps):
    wall, rust = [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        a = policy.step(**args)
        wall.append((time.perf_counter() - t0) * 1e3)
        rust.append(a.latency_ms)
    return wall, rust


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=str(REPO / "tests" / "fixtures" / "policy_tiny.safetensors"))
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    policy = robouniview.Policy(a.weights)
    cs, cg = robouniview.Camera.calvin_static(), robouniview.Camera.example_gripper()
    rs = np.random.RandomState(0)
    obs = np.zeros(15, np.float32)
    obs[14] = 1.0
    args = dict(
        rgb_static=rs.randint(0, 256, (cs.height, cs.width, 3), dtype=np.uint8),
        rgb_gripper=rs.randint(0, 256, (cg.height, cg.width, 3), dtype=np.uint8),
        calib_static=cs,
        calib_gripper=cg,
        robot_obs=obs,
        instruction="push the pink block to the left",
    )
    time_steps(policy, args, a.warmup)
    results = {"adapter": policy.adapter["description"], "weights": a.weights, "steps": a.steps}
    # calvin_env's images: the RGB view of PyBullet's RGBA buffer (strided, copied once) and
    # robot_obs in float64.
    rgba = [np.zeros((x.shape[0], x.shape[1], 4), np.uint8) for x in (args["rgb_static"], args["rgb_gripper"])]
    for buf, x in zip(rgba, (args["rgb_static"], args["rgb_gripper"])):
        buf[:, :, :3] = x
    calvin_args = {**args, "rgb_static": rgba[0][:, :, :3], "rgb_gripper": rgba[1][:, :, :3], "robot_obs": obs.astype(np.float64)}
    for name, kw in (("contiguous", args), ("calvin_strided", calvin_args)):
        wall, rust = time_steps(policy, kw, a.steps)
        over = [w - r for w, r in zip(wall, rust)]
        results[name] = {
            "python_step_median_ms": percentiles(wall)[0],
            "rust_step_median_ms": percentiles(rust)[0],
            "overhead_median_ms": percentiles(over)[0],
            "overhead_p90_ms": percentiles(over)[1],
        }
    vm_static = tuple(float(v) for v in np.asarray(np.eye(4)).reshape(16))
    t0 = time.perf_counter()
    for _ in range(1000):
        robouniview.Camera.from_calvin(vm_static, 10.0, 200, 200)
        robouniview.Camera.from_calvin(vm_static, 75.0, 84, 84)
    results["two_from_calvin_us"] = (time.perf_counter() - t0) / 1000 * 1e6

    if a.json:
        print(json.dumps(results))
        return
    print(f"adapter: {results['adapter']}")
    for name in ("contiguous", "calvin_strided"):
        r = results[name]
        print(
            f"{name:<15} python step {r['python_step_median_ms']:8.3f} ms   rust step {r['rust_step_median_ms']:8.3f} ms   "
            f"binding overhead median {r['overhead_median_ms'] * 1e3:7.1f} us  p90 {r['overhead_p90_ms'] * 1e3:7.1f} us"
        )
    print(f"two Camera.from_calvin calls: {results['two_from_calvin_us']:.1f} us")


if __name__ == "__main__":
    main()
