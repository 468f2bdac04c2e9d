"""The GIL is released while a step runs: a second Python thread makes progress during steps.

A background thread appends timestamps in a pure-Python loop; the main thread records when each
step call started and ended. Were the GIL held through the step, no timestamp could fall inside
a step (the background thread can only run when the main thread lets go of the GIL, and a step
call holds it from start to end unless it releases it)."""

import threading
import time

from conftest import synthetic_inputs


def test_second_thread_progresses_during_steps(policy):
    policy.reset()
    args = synthetic_inputs()
    policy.step(**args)  # warm
    ticks = []
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            ticks.append(time.perf_counter())

    worker = threading.Thread(target=spin, daemon=True)
    worker.start()
    windows = []
    try:
        for _ in range(10):
            t0 = time.perf_counter()
            policy.step(**args)
            windows.append((t0, time.perf_counter()))
            time.sleep(0.002)
    finally:
        stop.set()
        worker.join()
    ticks_sorted = sorted(ticks)
    inside = []
    for t0, t1 in windows:
        # Stay clear of the call's edges, where the main thread runs Python with the GIL.
        margin = 0.1 * (t1 - t0)
        inside.append(sum(1 for t in ticks_sorted if t0 + margin < t < t1 - margin))
    steps_with_progress = sum(n > 0 for n in inside)
    print(f"\nbackground-thread iterations inside each step: {inside}")
    assert steps_with_progress >= 8, inside
