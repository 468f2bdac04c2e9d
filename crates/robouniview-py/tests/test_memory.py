"""Steps of the tiny model without memory growth: resident memory, Python allocations
(tracemalloc) and live Python objects are measured after a warm-up and again after STEPS steps.

The loop is a robot's: a reset every 50 steps, three instructions in turn (a cycle of 150 steps),
a strided image every other step (the copy path), and every output read (arm, as_array,
warnings). The limits are per step, as they were over 1000 steps (16 KB resident, 64 B of Python
allocations, a tenth of an object): 300 steps (two cycles of the instructions) catch the same
leaks in a third of the time. Measured on lavapipe over 450 steps: resident +0.01 MB, Python
allocations +1.2 KB after the first 50 steps and +0.07 KB per 50 after, objects -1."""

import gc
import os
import resource
import tracemalloc

import numpy as np

from conftest import synthetic_inputs

INSTRUCTIONS = ["open the drawer", "push the pink block to the left", "  lift the blue block\n"]
STEPS = 300
# Per step: a leaked image copy (120 KB) or gripper image copy (21 KB) is over the resident limit,
# a leaked Action or small array (~200 B) over the Python one.
RSS_PER_STEP, PYTHON_PER_STEP, OBJECTS_PER_STEP = 16 * 1024, 64, 0.1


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


def test_steps_without_memory_growth(policy):
    run(policy, 100, 0)
    gc.collect()
    tracemalloc.start()
    rss0, snap0 = rss_bytes(), tracemalloc.take_snapshot()
    # Objects counted after the first snapshot and before the second, so that neither
    # snapshot's own objects count as growth (the second's are about 45).
    objects0 = len(gc.get_objects())
    total = run(policy, STEPS, 100)
    gc.collect()
    objects1 = len(gc.get_objects())
    rss1, snap1 = rss_bytes(), tracemalloc.take_snapshot()
    tracemalloc.stop()
    python_growth = sum(d.size_diff for d in snap1.compare_to(snap0, "filename"))
    print(
        f"\n{STEPS} steps: resident {rss0 / 2**20:.1f} -> {rss1 / 2**20:.1f} MB, Python allocations "
        f"{python_growth / 1024:+.1f} KB, live objects {objects0} -> {objects1}"
    )
    assert np.isfinite(total)
    assert rss1 - rss0 < STEPS * RSS_PER_STEP, (rss0, rss1)
    assert python_growth < STEPS * PYTHON_PER_STEP, python_growth
    assert objects1 - objects0 < STEPS * OBJECTS_PER_STEP, (objects0, objects1)
