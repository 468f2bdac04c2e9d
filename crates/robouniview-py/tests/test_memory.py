"""1000 steps of the tiny model without memory growth: resident memory, Python allocations
(tracemalloc) and live Python objects are measured after a warm-up and again after 1000 steps.

The loop is a robot's: a reset every 50 steps, three instructions in turn, a strided image
every other step (the copy path), and every output read (arm, as_array, warnings)."""

import gc
import os
import resource
import tracemalloc

import numpy as np

from conftest import synthetic_inputs

INSTRUCTIONS = ["open the drawer", "push the pink block to the left", "  lift the blue block\n"]


def rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:  # not Linux: peak resident memory instead
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def run(policy, steps, start):
    args = synthetic_inputs(1)
    rgba = np.zeros((200, 200, 4), np.uint8)
    rgba[:, :, :3] = args["rgb_static"]
    total = 0.0
    for s in range(start, start + steps):
        if s % 50 == 0:
            policy.reset()
        a = policy.step(
            rgba[:, :, :3] if s % 2 else args["rgb_static"],
            args["rgb_gripper"],
            args["calib_static"],
            args["calib_gripper"],
            args["robot_obs"],
            INSTRUCTIONS[(s // 50) % 3],
        )
        total += float(a.arm.sum()) + float(a.as_array()[6]) + len(a.warnings)
    return total


def test_thousand_steps_without_memory_growth(policy):
    run(policy, 100, 0)
    gc.collect()
    tracemalloc.start()
    rss0, snap0, objects0 = rss_bytes(), tracemalloc.take_snapshot(), len(gc.get_objects())
    total = run(policy, 1000, 100)
    gc.collect()
    rss1, snap1, objects1 = rss_bytes(), tracemalloc.take_snapshot(), len(gc.get_objects())
    tracemalloc.stop()
    python_growth = sum(d.size_diff for d in snap1.compare_to(snap0, "filename"))
    print(
        f"\n1000 steps: resident {rss0 / 2**20:.1f} -> {rss1 / 2**20:.1f} MB, Python allocations "
        f"{python_growth / 1024:+.1f} KB, live objects {objects0} -> {objects1}"
    )
    assert np.isfinite(total)
    # A leaked image copy (120 KB a step) would be 120 MB, a leaked Action or array ~0.2 MB.
    assert rss1 - rss0 < 16 * 2**20, (rss0, rss1)
    assert python_growth < 64 * 1024, python_growth
    assert objects1 - objects0 < 100, (objects0, objects1)
