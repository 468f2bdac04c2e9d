#!/usr/bin/env python3
"""Compare the engine's benchmark with the PyTorch one on the same CPU, protected against noise
from other processes, and print per-stage ratios (engine ms / PyTorch ms; below 1 means the
engine is faster).

    python reference/compare_bench.py --model tiny --rounds 2
    python reference/compare_bench.py --matmul 257x1024x4096 --rounds 3
    python reference/compare_bench.py --model paper --rounds 2 --single-core --json > cmp.json
    python reference/compare_bench.py --self-test

Protocol (reference/README.md, "Comparing with PyTorch"):

* Samples alternate, engine then PyTorch, ``--rounds`` times (E P E P ...), never at once: on a
  CPU adapter both sides want every core. A sample is one whole run of ``robouniview bench
  --json`` or ``bench_torch.py --json`` (its ``--warmup`` untimed and ``--steps`` timed steps);
  its value per stage is the median that run reports.
* During each sample the script measures how much CPU the rest of the machine used: busy time
  from ``/proc/stat`` (user, nice, system, irq, softirq and the hypervisor's steal) over the
  sample, minus the CPU time of the sample's own process tree (``getrusage(RUSAGE_CHILDREN)``)
  and of this script. The window is the child's whole life, its load or model build included,
  so the measurement errs on the noisy side.
* A sample is quiet when the others used less than ``--quiet`` of one core on average
  (default 0.10: 10 % of a core). With ``--single-core`` the test is on the pinned core only
  (``cpuN`` of ``/proc/stat``): work on the other cores competes only for shared caches and
  memory bandwidth (the machine-wide figure is printed too). ``--wait-quiet S`` waits, before
  each sample, up to S seconds for a second in which the others stay under the threshold.
* The ratio of a stage is the median of the quiet samples of the engine over the median of the
  quiet samples of PyTorch. When either side has no quiet sample, a loud warning says so and
  the ratios are taken from all samples and labelled NOISY (``--require-quiet``: exit status 3).

Modes: by default each side uses its own thread defaults (lavapipe one thread per CPU, torch
its choice, printed). ``--single-core [CPU]`` pins both to one CPU (default: the last one this
script may run on) with ``LP_NUM_THREADS=1`` for lavapipe and ``--threads 1`` for torch: a
one-thread-against-one-thread ratio that other processes on the other cores disturb little.

With ``--json`` one JSON object goes to stdout (the table goes to stderr): mode, quiet
threshold, machine (CPUs, load average at start), engine (adapter, backend, kernels, weight
storage), PyTorch (version, threads, device, dtype), every sample with its load measurement,
and the per-stage result with the basis it was computed from (``"quiet"`` or ``"noisy"``).
Needs the reference venv for the PyTorch side (``--python``) and a release build of the engine.
"""
import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_ENGINE = os.path.join(ROOT, "target", "release", "robouniview")
BENCH_TORCH = os.path.join(ROOT, "reference", "bench_torch.py")

# Other processes may use this fraction of one core, on average over a sample, for the sample
# to count as quiet. 10 % is about as strict as the accounting allows (/proc/stat clock ticks
# against the child's exact CPU time: a few % of a core over a few seconds) and small next to
# the disturbance that matters: a 2-thread PyTorch run on 2 cores slows 3-5x when another
# process holds one core.
QUIET_DEFAULT = 0.10

# Stage order in the table (both benchmarks' stage names; the engine's JSON map is sorted).
STAGE_ORDER = ["text", "preprocess", "cameras", "vit", "uvformer", "gripper", "decoder", "head", "lstm",
               "step", "matmul"]

# /proc/stat cpu line: user nice system idle iowait irq softirq steal guest guest_nice (guest
# time is already counted in user). Busy = everything but idle and iowait.
BUSY_FIELDS = (0, 1, 2, 5, 6, 7)
STEAL_FIELD = 7


# --------------------------------------------------------------------------------------------
# Load measurement
# --------------------------------------------------------------------------------------------
def parse_proc_stat(text):
    """{"cpu": (busy_ticks, steal_ticks), "cpu0": ..., ...} from the text of /proc/stat."""
    out = {}
    for line in text.splitlines():
        parts = line.split()
        if not parts or not parts[0].startswith("cpu"):
            continue
        v = [int(x) for x in parts[1:]] + [0] * 10
        out[parts[0]] = (sum(v[i] for i in BUSY_FIELDS), v[STEAL_FIELD])
    if "cpu" not in out:
        raise ValueError("no 'cpu' line in /proc/stat")
    return out


def read_proc_stat():
    with open("/proc/stat") as f:
        return parse_proc_stat(f.read())


def cpu_seconds(usage):
    return usage.ru_utime + usage.ru_stime


def load_between(stat0, stat1, wall_s, own_s, tick_hz, core=None, own_on_core_s=None):
    """What the rest of the machine used while a sample ran.

    own_s: CPU seconds of the sample's process tree and this script. Returns seconds and
    average cores (seconds / wall) of the others, machine-wide and, with ``core``, on that CPU,
    where the pinned child ran ``own_on_core_s`` (default own_s) of its own time."""
    wall = max(wall_s, 1e-9)
    busy = (stat1["cpu"][0] - stat0["cpu"][0]) / tick_hz
    steal = (stat1["cpu"][1] - stat0["cpu"][1]) / tick_hz
    load = {
        "wall_s": wall_s,
        "own_cpu_s": own_s,
        "own_cores": own_s / wall,
        "other_cpu_s": busy - own_s,
        "other_cores": (busy - own_s) / wall,
        "steal_cores": steal / wall,
    }
    if core is not None:
        key = f"cpu{core}"
        busy_core = (stat1[key][0] - stat0[key][0]) / tick_hz
        load["core"] = core
        load["core_other_cores"] = (busy_core - (own_s if own_on_core_s is None else own_on_core_s)) / wall
    return load


def is_quiet(load, threshold):
    """Quiet: others used less than ``threshold`` of one core on average, on the pinned core
    when there is one, else on the whole machine."""
    key = "core_other_cores" if "core_other_cores" in load else "other_cores"
    return load[key] < threshold


def wait_until_quiet(threshold, core, max_s, tick_hz, probe_s=1.0):
    """Before a sample: probe the others' load over ``probe_s`` until it is under the threshold,
    for at most ``max_s``. Returns (seconds waited, whether the last probe was quiet)."""
    t0 = time.monotonic()
    while True:
        s0, me0 = read_proc_stat(), resource.getrusage(resource.RUSAGE_SELF)
        time.sleep(probe_s)
        s1, me1 = read_proc_stat(), resource.getrusage(resource.RUSAGE_SELF)
        me = cpu_seconds(me1) - cpu_seconds(me0)
        quiet = is_quiet(load_between(s0, s1, probe_s, me, tick_hz, core, own_on_core_s=0.0), threshold)
        waited = time.monotonic() - t0
        if quiet or waited >= max_s:
            return waited, quiet


# --------------------------------------------------------------------------------------------
# Samples
# --------------------------------------------------------------------------------------------
def run_sample(cmd, env, core, tick_hz):
    """Run one benchmark process; returns (its JSON report, the load measurement)."""
    print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
    pin = (lambda: os.sched_setaffinity(0, {core})) if core is not None else None
    stat0, ch0, me0 = read_proc_stat(), resource.getrusage(resource.RUSAGE_CHILDREN), resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, preexec_fn=pin)
    wall = time.monotonic() - t0
    stat1, ch1, me1 = read_proc_stat(), resource.getrusage(resource.RUSAGE_CHILDREN), resource.getrusage(resource.RUSAGE_SELF)
    if proc.returncode != 0:
        tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-15:])
        raise SystemExit(f"compare_bench: `{' '.join(cmd)}` failed (exit status {proc.returncode}):\n{tail}")
    lines = proc.stdout.strip().splitlines()
    try:
        report = json.loads(lines[-1])
    except (IndexError, json.JSONDecodeError):
        raise SystemExit(f"compare_bench: `{' '.join(cmd)}` printed no JSON report on its last line")
    child = cpu_seconds(ch1) - cpu_seconds(ch0)
    me = cpu_seconds(me1) - cpu_seconds(me0)
    # This script is not pinned: only the child's time is known to be on the pinned core.
    return report, load_between(stat0, stat1, wall, child + me, tick_hz, core, own_on_core_s=child)


def stage_values(side, report):
    """{stage: median ms} of one report, and its GFLOP/s (matmul) or None."""
    if report.get("matmul") is not None and not report.get("stages", {}).get("matmul"):
        vals = {"matmul": report["matmul"]["median_ms"]}  # bench_torch.py
    else:
        # Stages with counts only (an adapter without timestamps) have no time to compare.
        vals = {k: v["median_ms"] for k, v in report["stages"].items() if "median_ms" in v}
    return vals, report.get("gflops")


# --------------------------------------------------------------------------------------------
# Summary
# --------------------------------------------------------------------------------------------
def ordered(names):
    known = [s for s in STAGE_ORDER if s in names]
    return known + sorted(n for n in names if n not in STAGE_ORDER)


def summarize(samples):
    """Per-stage medians and ratios. Each sample: {"side", "quiet", "stages": {name: ms}}.
    Quiet samples only when both sides have one; else all samples, flagged noisy."""
    sides = ("engine", "pytorch")
    quiet = {s: [x for x in samples if x["side"] == s and x["quiet"]] for s in sides}
    every = {s: [x for x in samples if x["side"] == s] for s in sides}
    basis = "quiet" if all(quiet[s] for s in sides) else "noisy"
    use = quiet if basis == "quiet" else every
    names = ordered({n for x in samples for n in x["stages"]})
    stages = {}
    for n in names:
        row = {}
        for s in sides:
            v = [x["stages"][n] for x in use[s] if n in x["stages"]]
            if v:
                med = statistics.median(v)
                row[s] = {"median_ms": med, "n": len(v), "min_ms": min(v), "max_ms": max(v),
                          "spread": (max(v) - min(v)) / med if med > 0 else 0.0}
        if "engine" in row and "pytorch" in row and row["pytorch"]["median_ms"] > 0:
            row["ratio"] = row["engine"]["median_ms"] / row["pytorch"]["median_ms"]
        stages[n] = row
    return {"basis": basis, "quiet_samples": {s: len(quiet[s]) for s in sides},
            "samples": {s: len(every[s]) for s in sides}, "stages": stages}


def table(summary, samples, meta):
    out = []
    thr = meta["quiet_threshold"]
    where = f"on cpu{meta['core']}" if meta["core"] is not None else "machine-wide"
    out.append(f"mode {meta['mode']}; {meta['what']}; {meta['rounds']} rounds (engine, PyTorch alternating); "
               f"--steps {meta['steps']} --warmup {meta['warmup']}")
    la = meta["machine"]["load_average_start"]
    out.append(f"machine: {meta['machine']['cpus']} CPUs, load average at start {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")
    e, p = meta["engine"], meta["pytorch"]
    out.append(f"engine: {e['adapter']} ({e['backend']}, {e['device_type']}), kernels {e['kernels']}, "
               f"weights {e['weight_storage']}, LP_NUM_THREADS={e['lp_num_threads']}")
    out.append(f"PyTorch {p['torch']} on {p['device']}, {p['dtype']}, {p['threads']} threads")
    out.append(f"quiet = other processes used < {thr:.2f} of one core on average during the sample ({where})")
    out.append("")
    extra = "cpu{} others".format(meta["core"]) if meta["core"] is not None else ""
    out.append(f"{'#':>2} {'side':<8} {'wall s':>7} {'own cores':>9} {'others':>7} {extra:>11} {'steal':>6} "
               f"{'quiet':>5} {'key ms':>10}")
    key = "matmul" if meta["matmul"] else "step"
    for i, s in enumerate(samples, 1):
        ld = s["load"]
        core = f"{ld['core_other_cores']:>11.2f}" if "core_other_cores" in ld else f"{'':>11}"
        v = s["stages"].get(key)
        v = "-" if v is None else f"{v:.2f}"
        out.append(f"{i:>2} {s['side']:<8} {ld['wall_s']:>7.1f} {ld['own_cores']:>9.2f} {ld['other_cores']:>7.2f} "
                   f"{core} {ld['steal_cores']:>6.2f} {'yes' if s['quiet'] else 'NO':>5} "
                   f"{v:>10}")
    out.append(f"(cores: CPU seconds / wall seconds; key ms: the sample's {key} median)")
    out.append("")
    q = summary["quiet_samples"]
    if summary["basis"] == "quiet":
        out.append(f"per stage, median of the quiet samples (engine {q['engine']} of {summary['samples']['engine']}, "
                   f"PyTorch {q['pytorch']} of {summary['samples']['pytorch']}):")
    else:
        out.extend(noisy_banner(summary, meta["core"] is not None))
        out.append("per stage, NOISY: median of ALL samples:")
    out.append(f"{'stage':<12} {'engine ms':>12} {'spread':>7} {'pytorch ms':>12} {'spread':>7} {'ratio':>8}")
    for n, row in summary["stages"].items():
        cells = []
        for s in ("engine", "pytorch"):
            if s in row:
                cells.append(f"{row[s]['median_ms']:>12.3f} {100 * row[s]['spread']:>6.0f}%")
            else:
                cells.append(f"{'-':>12} {'':>7}")
        ratio = f"{row['ratio']:>8.3f}" if "ratio" in row else f"{'-':>8}"
        label = "" if summary["basis"] == "quiet" or "ratio" not in row else "  NOISY"
        out.append(f"{n:<12} {cells[0]} {cells[1]} {ratio}{label}")
    out.append("(ratio: engine ms / PyTorch ms, below 1 = engine faster; spread: (max - min) / median "
               "of the samples used)")
    if meta["matmul"]:
        g = {s: [x["gflops"] for x in samples if x["side"] == s and x["gflops"] and
                 (x["quiet"] or summary["basis"] == "noisy")] for s in ("engine", "pytorch")}
        if g["engine"] and g["pytorch"]:
            out.append(f"matmul {meta['what'].split()[-1]}: engine {statistics.median(g['engine']):.1f} GFLOP/s, "
                       f"PyTorch {statistics.median(g['pytorch']):.1f} GFLOP/s")
    return "\n".join(out)


def noisy_banner(summary, single_core=False):
    q = summary["quiet_samples"]
    also = "" if single_core else ", or with --single-core"
    return ["!" * 96,
            f"!!! NO QUIET SAMPLES: engine {q['engine']} of {summary['samples']['engine']}, PyTorch {q['pytorch']} "
            f"of {summary['samples']['pytorch']} quiet.",
            "!!! Other processes were busy: the ratios below come from ALL samples and are NOISY; do not quote them.",
            f"!!! Run again when the machine is idle (load average < 0.2), with more --rounds or --wait-quiet{also}.",
            "!" * 96]


# --------------------------------------------------------------------------------------------
# Self-test (synthetic samples; not part of CI)
# --------------------------------------------------------------------------------------------
def self_test():
    tick = 100
    stat = "cpu  {u} 0 {s} 5000 0 0 0 {st} 0 0\ncpu0 {u0} 0 0 2500 0 0 0 0 0 0\ncpu1 {u1} 0 {s} 2500 0 0 0 {st} 0 0\nintr 1\n"
    s0 = parse_proc_stat(stat.format(u=1000, s=100, st=0, u0=600, u1=400))
    assert s0["cpu"] == (1100, 0) and s0["cpu0"] == (600, 0) and s0["cpu1"] == (500, 0), s0
    # 10 s sample, the child used 10.0 CPU s: the machine was busy 10.5 s (others 0.05 cores).
    s1 = parse_proc_stat(stat.format(u=2000, s=150, st=0, u0=1600, u1=400))
    ld = load_between(s0, s1, 10.0, 10.0, tick)
    assert abs(ld["other_cores"] - 0.05) < 1e-12 and abs(ld["own_cores"] - 1.0) < 1e-12, ld
    assert is_quiet(ld, QUIET_DEFAULT)
    # Others at 0.35 cores (1 s of steal included): noisy; the threshold is strict (< 0.10).
    s2 = parse_proc_stat(stat.format(u=2150, s=200, st=100, u0=1600, u1=400))
    ld2 = load_between(s0, s2, 10.0, 10.0, tick)
    assert abs(ld2["other_cores"] - 0.35) < 1e-12 and abs(ld2["steal_cores"] - 0.1) < 1e-12, ld2
    assert not is_quiet(ld2, QUIET_DEFAULT)
    assert not is_quiet(dict(other_cores=0.10), 0.10) and is_quiet(dict(other_cores=0.0999), 0.10)
    # Pinned to cpu0: the others' time is all on cpu1, so the sample is quiet on its core.
    ld3 = load_between(s0, s2, 10.0, 10.0, tick, core=0)
    assert abs(ld3["core_other_cores"]) < 1e-12 and is_quiet(ld3, QUIET_DEFAULT), ld3
    ld4 = load_between(s0, s2, 10.0, 8.0, tick, core=0)  # 2 s on cpu0 that the child did not use
    assert abs(ld4["core_other_cores"] - 0.2) < 1e-12 and not is_quiet(ld4, QUIET_DEFAULT), ld4

    def smp(side, quiet, step, vit=None):
        st = {"step": step}
        if vit is not None:
            st["vit"] = vit
        return {"side": side, "quiet": quiet, "stages": st, "gflops": None}

    # Quiet medians only: the noisy engine sample (300) and PyTorch sample (900) are left out.
    samples = [smp("engine", True, 100, 10), smp("pytorch", True, 200, 40), smp("engine", False, 300, 30),
               smp("pytorch", False, 900, 90), smp("engine", True, 110, 12), smp("pytorch", True, 220, 44)]
    s = summarize(samples)
    assert s["basis"] == "quiet" and s["quiet_samples"] == {"engine": 2, "pytorch": 2}, s
    assert abs(s["stages"]["step"]["ratio"] - 105 / 210) < 1e-12, s["stages"]["step"]
    assert abs(s["stages"]["vit"]["ratio"] - 11 / 42) < 1e-12
    assert s["stages"]["step"]["engine"]["n"] == 2 and list(s["stages"]) == ["vit", "step"]
    # One side with no quiet sample: every sample counts, and the result says noisy.
    samples = [smp("engine", True, 100), smp("pytorch", False, 200), smp("engine", False, 300),
               smp("pytorch", False, 400)]
    s = summarize(samples)
    assert s["basis"] == "noisy" and s["quiet_samples"] == {"engine": 1, "pytorch": 0}, s
    assert abs(s["stages"]["step"]["ratio"] - 200 / 300) < 1e-12, s["stages"]["step"]
    assert any("NO QUIET SAMPLES" in line for line in noisy_banner(s))
    # A stage only one side has (the engine's host-side "text") gets no ratio.
    s = summarize([{"side": "engine", "quiet": True, "stages": {"text": 1.0, "step": 2.0}, "gflops": None},
                   {"side": "pytorch", "quiet": True, "stages": {"step": 4.0}, "gflops": None}])
    assert "ratio" not in s["stages"]["text"] and s["stages"]["step"]["ratio"] == 0.5
    assert list(s["stages"]) == ["text", "step"]
    # stage_values reads both reports' matmul forms.
    assert stage_values("engine", {"stages": {"matmul": {"median_ms": 3.0}}, "gflops": 7.0}) == ({"matmul": 3.0}, 7.0)
    assert stage_values("pytorch", {"stages": {}, "matmul": {"median_ms": 2.0}, "gflops": 9.0}) == ({"matmul": 2.0}, 9.0)
    # The real /proc/stat parses and has one line per CPU.
    real = read_proc_stat()
    assert "cpu0" in real and real["cpu"][0] >= real["cpu0"][0], real
    print("compare_bench self-test: OK (load accounting, quiet/noisy classification, medians, ratios)")
    return 0


# --------------------------------------------------------------------------------------------
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="paper", choices=["paper", "tiny"])
    ap.add_argument("--matmul", metavar="MxKxN", help="compare one matmul instead of the model")
    ap.add_argument("--rounds", type=int, default=2, help="engine + PyTorch pairs (default 2)")
    ap.add_argument("--steps", type=int, default=None, help="timed steps per sample (default: model 3, matmul 30)")
    ap.add_argument("--warmup", type=int, default=None, help="untimed steps per sample (default: model 1, matmul 10)")
    ap.add_argument("--quiet", type=float, default=QUIET_DEFAULT, metavar="CORES",
                    help=f"a sample is quiet when others used less than this many cores on average "
                         f"(default {QUIET_DEFAULT})")
    ap.add_argument("--single-core", nargs="?", const=-1, type=int, default=None, metavar="CPU",
                    help="pin both sides to one CPU (default: the last allowed), one thread each")
    ap.add_argument("--wait-quiet", type=float, default=0.0, metavar="SECONDS",
                    help="before each sample wait (up to this long) for a quiet second (default 0: do not wait)")
    ap.add_argument("--torch-threads", type=int, default=None, help="torch threads (default mode; default: torch's)")
    ap.add_argument("--engine-arg", action="append", default=[], metavar="ARG",
                    help="extra argument for `robouniview bench` (repeatable), e.g. --engine-arg=--weights-f16")
    ap.add_argument("--engine", default=DEFAULT_ENGINE)
    ap.add_argument("--python", default=sys.executable, help="the reference venv's python")
    ap.add_argument("--json", action="store_true", help="one JSON summary on stdout; the table goes to stderr")
    ap.add_argument("--require-quiet", action="store_true", help="exit status 3 when there were no quiet samples")
    ap.add_argument("--self-test", action="store_true", help="check the accounting on synthetic samples and exit")
    a = ap.parse_args(argv)
    if a.self_test:
        return self_test()
    if a.rounds < 1:
        ap.error("--rounds must be >= 1 (2 or more to see the spread)")
    if not 0 < a.quiet:
        ap.error("--quiet must be > 0 (cores)")
    if not os.access(a.engine, os.X_OK):
        ap.error(f"engine binary {a.engine} not found: build it with `cargo build --release`")
    steps = a.steps if a.steps is not None else (30 if a.matmul else 3)
    warmup = a.warmup if a.warmup is not None else (10 if a.matmul else 1)

    core = None
    if a.single_core is not None:
        allowed = sorted(os.sched_getaffinity(0))
        core = allowed[-1] if a.single_core < 0 else a.single_core
        if core not in allowed:
            ap.error(f"--single-core {core}: not one of the CPUs this process may use ({allowed})")
        if a.torch_threads not in (None, 1):
            ap.error("--single-core runs torch on 1 thread: leave out --torch-threads")

    common = ["--steps", str(steps), "--warmup", str(warmup), "--json"]
    what = ["--matmul", a.matmul] if a.matmul else ["--model", a.model]
    eng_cmd = [a.engine, "bench"] + what + common + a.engine_arg
    ref_cmd = [a.python, BENCH_TORCH] + what + ([] if a.matmul else ["--stage", "all"]) + common
    eng_env, ref_env = dict(os.environ), dict(os.environ)
    if core is not None:
        eng_env["LP_NUM_THREADS"] = "1"  # lavapipe's worker threads
        ref_cmd += ["--threads", "1"]
        ref_env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    elif a.torch_threads is not None:
        ref_cmd += ["--threads", str(a.torch_threads)]

    tick = os.sysconf("SC_CLK_TCK")
    load_start = os.getloadavg()
    print(f"compare_bench: load average at start {load_start[0]:.2f} {load_start[1]:.2f} {load_start[2]:.2f}",
          file=sys.stderr)
    samples, reports = [], {"engine": None, "pytorch": None}
    for r in range(a.rounds):
        for side, cmd, env in (("engine", eng_cmd, eng_env), ("pytorch", ref_cmd, ref_env)):
            waited = 0.0
            if a.wait_quiet > 0:
                waited, calm = wait_until_quiet(a.quiet, core, a.wait_quiet, tick)
                print(f"  waited {waited:.0f} s for a quiet second: {'found' if calm else 'none, running anyway'}",
                      file=sys.stderr, flush=True)
            rep, load = run_sample(cmd, env, core, tick)
            vals, gflops = stage_values(side, rep)
            quiet = is_quiet(load, a.quiet)
            samples.append({"side": side, "round": r + 1, "quiet": quiet, "load": load, "stages": vals,
                            "gflops": gflops, "load_average_1m": os.getloadavg()[0], "waited_s": waited})
            reports[side] = reports[side] or rep
            print(f"  round {r + 1} {side}: {load['wall_s']:.1f} s, own {load['own_cores']:.2f} cores, "
                  f"others {load['other_cores']:.2f} cores" +
                  (f" ({load['core_other_cores']:.2f} on cpu{core})" if core is not None else "") +
                  f": {'quiet' if quiet else 'NOISY'}", file=sys.stderr, flush=True)

    e, p = reports["engine"], reports["pytorch"]
    meta = {
        "mode": "single-core" if core is not None else "default",
        "what": f"matmul {a.matmul}" if a.matmul else f"model {a.model}",
        "matmul": a.matmul,
        "model": None if a.matmul else a.model,
        "core": core,
        "rounds": a.rounds,
        "steps": steps,
        "warmup": warmup,
        "quiet_threshold": a.quiet,
        "quiet_on": f"cpu{core}" if core is not None else "machine",
        "wait_quiet_s": a.wait_quiet,
        "machine": {"cpus": os.cpu_count(), "load_average_start": list(load_start),
                    "load_average_end": list(os.getloadavg())},
        "engine": {"command": eng_cmd, "adapter": e.get("adapter"), "backend": e.get("backend"),
                   "device_type": e.get("device_type"), "kernels": e.get("kernels"),
                   "weight_storage": e.get("weight_storage"),
                   "lp_num_threads": eng_env.get("LP_NUM_THREADS", "unset (one per CPU)")},
        "pytorch": {"command": ref_cmd, "torch": p.get("torch"), "threads": p.get("threads"),
                    "device": p.get("device", "cpu"), "dtype": p.get("dtype", "fp32")},
    }
    summary = summarize(samples)
    text = table(summary, samples, meta)
    print(text, file=sys.stderr if a.json else sys.stdout, flush=True)
    if summary["basis"] == "noisy":
        summary["warning"] = "no quiet samples on at least one side: ratios from all samples, noisy"
    if a.json:
        print(json.dumps(dict(meta, result=summary, samples=samples)))
    return 3 if a.require_quiet and summary["basis"] == "noisy" else 0


if __name__ == "__main__":
    sys.exit(main())
