"""CALVIN's long-horizon evaluation at scale: N environment workers stepping through one batched
policy, on one machine or across machines through Ray.

    python -m robouniview.calvin.evaluate --weights W --dataset dataset/task_ABC_D --workers 8
    python -m robouniview.calvin.evaluate --server 10.0.0.5:8000 --api-key K --dataset D --workers 8
    python -m robouniview.calvin.evaluate --weights W --dataset D --ray --workers 64  # 1 server per GPU

    from robouniview.calvin.evaluate import evaluate
    summary = evaluate(weights="W", env_factory=CalvinEnvFactory("dataset/task_ABC_D"), workers=8)

What it runs is the harness's (github mees/calvin, `calvin_models/calvin_agent/evaluation/
evaluate_policy.py`): the chains of `get_sequences(NUM_SEQUENCES)` (`multistep_sequences.py`),
each started with `env.reset(robot_obs, scene_obs)` from `get_env_state_for_initial_condition`
(`utils.py`); each subtask with `model.reset()`, the instruction `val_annotations[subtask][0]`
(its first line, as RoboUniView's `rollout` keeps it), `start_info = env.get_info()`, then up to
`EP_LEN` (360) steps of `model.step(obs, instruction)` and `env.step(action)`, the subtask a
success as soon as `task_oracle.get_task_info_for_set(start_info, current_info, {subtask})` is
not empty; a chain ends at its first failed subtask. The table is `print_and_save`'s (success
rate after 1..5 subtasks, average length). With calvin_agent importable these pieces are
calvin_agent's own (`CalvinHarness`); any object with the same four members (`sequences`,
`initial_env_state`, `annotation`, `task_oracle`) stands in for it (the tests' stand-in).

How it scales:
- Workers are processes, each with its own environment and its own robot slot on the policy:
  either the in-process `robouniview.Policy` loaded here with `max_robots` = `max_batch` = N (the
  workers' steps that arrive within `batch_wait_ms` of each other run as one `step_batch`), or a
  `robouniview serve` endpoint (each worker one connection, the server batches).
- With Ray (`ray=True`): workers are Ray actors, one `robouniview serve` per GPU as an actor with
  `num_gpus=1` (on its node's address, with a fresh API key), workers assigned to servers in
  turn.
- Results do not depend on the order or the worker a chain runs on: each chain starts from its
  own reset, each subtask from an empty history of that worker's robot, and the global random
  generators (random, numpy, torch when loaded) are seeded per chain (`chain_seed`). With
  `max_batch=1` a robot's steps are bit-identical to stepping alone (the runtime's guarantee);
  with batches they agree to about 1e-5 relative (docs/server.md), which can flip a result only
  where an action sits on a float16 rounding edge of the environment.
- One JSON line per chain (`out`): its index, initial state, sequence, each subtask's success and
  steps, the chain's length, an `error` when the environment or the policy raised (that chain
  counts as failed at that subtask; the others go on), and timings. Run again with the same file
  to resume: chains already in it are skipped. A worker process that dies takes its chain back
  into the queue (up to `max_retries` times) and is replaced. A worker still on one chain after
  `chain_timeout_s` (CHAIN_TIMEOUT_S, an hour; a hung simulator) is killed and replaced, and that
  chain is written as failed with a timeout error (not run again).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import pickle
import random
import secrets
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

__all__ = [
    "CHAIN_TIMEOUT_S",
    "EP_LEN",
    "NUM_SEQUENCES",
    "CalvinEnvFactory",
    "CalvinHarness",
    "Summary",
    "chain_outcome",
    "chain_seed",
    "count_success",
    "evaluate",
    "format_table",
    "load_results",
    "run_chain",
]

#: The harness's episode length per subtask and number of chains (evaluate_policy.py).
EP_LEN = 360
NUM_SEQUENCES = 1000
#: The default longest time a worker may spend on one chain before it counts as hung: a CALVIN
#: chain is at most 5 x EP_LEN = 1800 steps, 2 s a step.
CHAIN_TIMEOUT_S = 3600.0


# --------------------------------------------------------------------------------------------
# The harness's pieces


class CalvinHarness:
    """CALVIN's own evaluation pieces, from calvin_agent (needs the calvin repository's
    `calvin_models` installed: see docs/calvin.md):

    - `sequences(n)`: `calvin_agent.evaluation.multistep_sequences.get_sequences(n)`;
    - `initial_env_state(initial_state)`: `calvin_agent.evaluation.utils.
      get_env_state_for_initial_condition` -> (robot_obs, scene_obs);
    - `task_oracle`: `hydra.utils.instantiate` of `conf/callbacks/rollout/tasks/
      new_playtable_tasks.yaml` (calvin_env's `Tasks`), as evaluate_policy does;
    - `annotation(subtask)`: `conf/annotations/new_playtable_validation.yaml`[subtask][0].

    `conf_dir`: calvin_models/conf (default: next to the installed calvin_agent package, where
    evaluate_policy finds it)."""

    def __init__(self, conf_dir: Optional[str] = None):
        try:
            import calvin_agent
            import hydra
            from calvin_agent.evaluation.multistep_sequences import get_sequences
            from calvin_agent.evaluation.utils import get_env_state_for_initial_condition
            from omegaconf import OmegaConf
        except ImportError as e:
            raise ImportError(
                f"robouniview.calvin.evaluate: CALVIN's harness is not importable ({e}); install the calvin "
                "repository's calvin_models (docs/calvin.md), or pass harness= an object with sequences, "
                "initial_env_state, annotation and task_oracle"
            ) from e
        conf = Path(conf_dir) if conf_dir else Path(calvin_agent.__file__).resolve().parents[1] / "conf"
        self._get_sequences = get_sequences
        self._initial = get_env_state_for_initial_condition
        self.task_oracle = hydra.utils.instantiate(OmegaConf.load(conf / "callbacks/rollout/tasks/new_playtable_tasks.yaml"))
        self._annotations = OmegaConf.load(conf / "annotations/new_playtable_validation.yaml")

    def sequences(self, num: int) -> List[Tuple[Dict[str, Any], Tuple[str, ...]]]:
        return [(dict(state), tuple(seq)) for state, seq in self._get_sequences(num)]

    def initial_env_state(self, initial_state: Dict[str, Any]):
        return self._initial(initial_state)

    def annotation(self, subtask: str) -> str:
        return str(self._annotations[subtask][0])


class CalvinEnvFactory:
    """Builds calvin_env's environment in a worker, picklable. `CalvinEnvFactory(dataset)` is
    calvin_agent's `make_env(dataset)`: `calvin_env.envs.play_table_env.get_env(dataset /
    "validation", show_gui=False)`, which reads `validation/.hydra/merged_config.yaml` (the
    dataset's cameras, robot, scene and env settings) and nothing else of the dataset.
    `CalvinEnvFactory(None, scene="calvin_scene_D")` composes the same from calvin_env's own
    configurations instead (no dataset: docs/calvin.md, "Without a dataset")."""

    def __init__(self, dataset: Optional[str] = None, *, scene: str = "calvin_scene_D", use_egl: Optional[bool] = None):
        self.dataset, self.scene, self.use_egl = dataset, scene, use_egl

    def __call__(self):
        if self.dataset is not None:
            from calvin_env.envs.play_table_env import get_env

            return get_env(Path(self.dataset) / "validation", show_gui=False)
        return calvin_env_from_configs(self.scene, use_egl=self.use_egl)


def calvin_env_from_configs(scene: str = "calvin_scene_D", *, use_egl: Optional[bool] = None, cameras: str = "static_and_gripper"):
    """calvin_env's `PlayTableSimEnv` from its own configuration folder (`conf/`), without a
    dataset: `config_data_collection.yaml` with `cameras=static_and_gripper`, the scene given
    (`calvin_scene_D` is the ABC->D and D->D test scene) and `use_vr=false`, instantiated as
    `get_env` does (`show_gui=False, use_vr=False, use_scene_info=True`). `use_egl`: None keeps
    the configuration's (`true`: PyBullet's EGL plugin; `false`: its TinyRenderer on the CPU)."""
    import calvin_env
    import hydra
    from hydra import compose, initialize_config_dir

    conf = Path(calvin_env.__file__).resolve().parents[1] / "conf"
    overrides = [f"cameras={cameras}", f"scene={scene}", "use_vr=false"]
    if use_egl is not None:
        overrides.append(f"env.use_egl={'true' if use_egl else 'false'}")
    hydra.core.global_hydra.GlobalHydra.instance().clear()
    try:
        init = initialize_config_dir(config_dir=str(conf), version_base=None)
    except TypeError:  # hydra-core 1.1 (calvin_models pins 1.1.1) has no version_base
        init = initialize_config_dir(config_dir=str(conf))
    with init:
        cfg = compose(config_name="config_data_collection", overrides=overrides)
    return hydra.utils.instantiate(cfg.env, show_gui=False, use_vr=False, use_scene_info=True)


# --------------------------------------------------------------------------------------------
# One chain


def chain_seed(base_seed: int, chain: int) -> int:
    """The seed of chain `chain`: the same wherever and whenever it runs."""
    return (int(base_seed) * 1_000_003 + int(chain)) % (2**32)


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.manual_seed(seed)


class _TimedPolicy:
    """Wraps a policy-like object (`step`, `reset`) and accumulates the time spent in it (wall
    and this process's CPU). With `defer_reset` (a `PolicyClient`), `reset()` rides on the next
    step request (`reset=True`) instead of costing a round trip of its own, which would wait
    behind the server's current batch."""

    def __init__(self, policy: Any, defer_reset: bool = False):
        self.policy = policy
        self.defer_reset = defer_reset
        self.pending_reset = False
        self.seconds = 0.0
        self.cpu_seconds = 0.0
        self.server_seconds = 0.0

    def step(self, *args: Any) -> Any:
        t, c = time.perf_counter(), time.process_time()
        try:
            if self.pending_reset:
                action = self.policy.step(*args, reset=True)
                self.pending_reset = False
            else:
                action = self.policy.step(*args)
        finally:
            self.seconds += time.perf_counter() - t
            self.cpu_seconds += time.process_time() - c
        timing = getattr(action, "server_timing", None)
        if timing:
            self.server_seconds += (float(timing.get("queue_ms", 0.0)) + float(timing.get("batch_ms", 0.0))) / 1e3
        return action

    def reset(self) -> None:
        if self.defer_reset:
            self.pending_reset = True
            return
        t, c = time.perf_counter(), time.process_time()
        try:
            self.policy.reset()
        finally:
            self.seconds += time.perf_counter() - t
            self.cpu_seconds += time.process_time() - c


def run_chain(env: Any, model: Any, harness: Any, chain: Dict[str, Any], *, ep_len: int = EP_LEN, seed: int = 0) -> Dict[str, Any]:
    """One chain as evaluate_policy's `evaluate_sequence` and `rollout` run it; the result line.
    `chain`: {"chain": index, "initial_state": {...}, "sequence": [subtask, ...]}. An exception
    from the environment or the policy ends the chain as failed at that subtask, with `error`."""
    _seed_everything(chain_seed(seed, chain["chain"]))
    policy = getattr(model, "policy", None)
    timed = isinstance(policy, _TimedPolicy)
    t_policy0 = policy.seconds if timed else 0.0
    c_policy0 = policy.cpu_seconds if timed else 0.0
    t_server0 = policy.server_seconds if timed else 0.0
    subtasks: List[Dict[str, Any]] = []
    error = None
    t_env = 0.0
    c_env = 0.0
    steps_total = 0
    t0, c0 = time.perf_counter(), time.process_time()
    oracle = harness.task_oracle
    try:
        robot_obs, scene_obs = harness.initial_env_state(chain["initial_state"])
        t, c = time.perf_counter(), time.process_time()
        env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
        t_env, c_env = t_env + time.perf_counter() - t, c_env + time.process_time() - c
        for subtask in chain["sequence"]:
            entry: Dict[str, Any] = {"subtask": subtask, "success": False, "steps": 0}
            subtasks.append(entry)
            t, c = time.perf_counter(), time.process_time()
            obs = env.get_obs()
            t_env, c_env = t_env + time.perf_counter() - t, c_env + time.process_time() - c
            instruction = harness.annotation(subtask).split("\n")[0]
            model.reset()
            t, c = time.perf_counter(), time.process_time()
            start_info = env.get_info()
            t_env, c_env = t_env + time.perf_counter() - t, c_env + time.process_time() - c
            for step in range(ep_len):
                action = model.step(obs, instruction)
                t, c = time.perf_counter(), time.process_time()
                obs, _, _, current_info = env.step(action)
                t_env, c_env = t_env + time.perf_counter() - t, c_env + time.process_time() - c
                entry["steps"] = step + 1
                steps_total += 1
                if len(oracle.get_task_info_for_set(start_info, current_info, {subtask})) > 0:
                    entry["success"] = True
                    break
            if not entry["success"]:
                break
    except Exception as e:  # the environment's or the policy's: this chain fails, the run goes on
        error = f"{type(e).__name__}: {e}"
        if subtasks:
            subtasks[-1]["error"] = error
        tb = traceback.format_exc(limit=8)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    result: Dict[str, Any] = {
        "chain": chain["chain"],
        "initial_state": chain["initial_state"],
        "sequence": list(chain["sequence"]),
        "subtasks": subtasks,
        "length": sum(1 for s in subtasks if s["success"]),
        "seed": chain_seed(seed, chain["chain"]),
    }
    if error is not None:
        result["error"] = error
        result["traceback"] = tb
    result["timing"] = {
        "wall_s": wall,
        "cpu_s": cpu,
        "steps": steps_total,
        "env_s": t_env,
        "env_cpu_s": c_env,
        "policy_s": (policy.seconds - t_policy0) if timed else None,
        "policy_cpu_s": (policy.cpu_seconds - c_policy0) if timed else None,
        "server_s": (policy.server_seconds - t_server0) if timed else None,
    }
    return result


def _failed_result(chain: Dict[str, Any], seed: int, error: str) -> Dict[str, Any]:
    """The result line of a chain that has no result of its own (its worker died or hung)."""
    return {
        "chain": chain["chain"],
        "initial_state": chain["initial_state"],
        "sequence": list(chain["sequence"]),
        "subtasks": [],
        "length": 0,
        "seed": chain_seed(seed, chain["chain"]),
        "error": error,
    }


def _timeout_error(chain_timeout_s: float, worker: str) -> str:
    return (
        f"timed out: {worker} was still on this chain after {chain_timeout_s:g} s (chain_timeout_s); "
        "it was killed and replaced, and the chain counts as failed"
    )


def chain_outcome(result: Dict[str, Any]) -> Tuple:
    """What must not depend on workers or order: the chain, its sequence, each subtask's success
    and steps, the error's presence."""
    return (
        result["chain"],
        tuple(result["sequence"]),
        tuple((s["subtask"], bool(s["success"]), int(s["steps"])) for s in result["subtasks"]),
        "error" in result,
    )


# --------------------------------------------------------------------------------------------
# The table


def count_success(lengths: Sequence[int]) -> List[float]:
    """calvin_agent's `count_success`: the share of chains with at least i successes, i = 1..5."""
    n = max(len(lengths), 1)
    return [sum(1 for x in lengths if x >= i) / n for i in range(1, 6)]


@dataclass
class Summary:
    """The evaluation's outcome: `results` one dict per chain (sorted by chain), the table's
    numbers, and the chains that ended in an error."""

    results: List[Dict[str, Any]]
    success_rates: List[float]
    avg_len: float
    errors: List[Dict[str, Any]] = field(default_factory=list)
    ran: int = 0
    wall_s: float = 0.0

    @property
    def chains(self) -> int:
        return len(self.results)

    def task_info(self) -> Dict[str, Dict[str, int]]:
        """Per subtask: successes and attempts (print_and_save's `task_info`)."""
        info: Dict[str, Dict[str, int]] = {}
        for r in self.results:
            for s in r["subtasks"]:
                t = info.setdefault(s["subtask"], {"success": 0, "total": 0})
                t["total"] += 1
                t["success"] += int(bool(s["success"]))
        return info

    def table(self) -> str:
        return format_table(self)


def format_table(summary: Summary) -> str:
    lines = [f"CALVIN long-horizon evaluation: {summary.chains} chains"]
    lines.append("| " + " | ".join(f"{i} task{'s' if i > 1 else ''}" for i in range(1, 6)) + " | avg. len |")
    lines.append("|" + " --- |" * 6)
    lines.append("| " + " | ".join(f"{sr * 100:.1f}%" for sr in summary.success_rates) + f" | {summary.avg_len:.2f} |")
    if summary.errors:
        lines.append(f"{len(summary.errors)} chain(s) ended in an error (counted as failed):")
        for r in summary.errors[:10]:
            lines.append(f"  chain {r['chain']}: {r['error']}")
    return "\n".join(lines)


def _summary(results: Iterable[Dict[str, Any]], ran: int = 0, wall_s: float = 0.0) -> Summary:
    rs = sorted(results, key=lambda r: r["chain"])
    lengths = [int(r["length"]) for r in rs]
    return Summary(
        results=rs,
        success_rates=count_success(lengths),
        avg_len=float(np.mean(lengths)) if lengths else 0.0,
        errors=[r for r in rs if "error" in r],
        ran=ran,
        wall_s=wall_s,
    )


# --------------------------------------------------------------------------------------------
# The results file


def load_results(path: "os.PathLike[str] | str") -> Dict[int, Dict[str, Any]]:
    """The chains already in a results file, by index (a torn last line is ignored)."""
    done: Dict[int, Dict[str, Any]] = {}
    p = Path(path)
    if not p.exists():
        return done
    with open(p, "r", encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                r = json.loads(line)
            except ValueError:
                continue
            if isinstance(r, dict) and isinstance(r.get("chain"), int) and "subtasks" in r:
                done[r["chain"]] = r
    return done


class _ResultsFile:
    """Appends one JSON line per chain, flushed and synced, so a crash loses at most the line
    being written (which resume then ignores)."""

    def __init__(self, path: Optional[Path]):
        self.path = path
        self.f = None
        if path is None:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        # A torn last line (a crash mid-write): cut it, so the next line starts clean.
        if path.exists() and path.stat().st_size > 0:
            with open(path, "rb+") as f:
                data = f.read()
                if not data.endswith(b"\n"):
                    f.truncate(data.rfind(b"\n") + 1)
        self.f = open(path, "a", encoding="utf-8")

    def write(self, result: Dict[str, Any]) -> None:
        if self.f is None:
            return
        self.f.write(json.dumps(result, sort_keys=False) + "\n")
        self.f.flush()
        with contextlib.suppress(OSError):
            os.fsync(self.f.fileno())

    def close(self) -> None:
        if self.f is not None:
            self.f.close()


# --------------------------------------------------------------------------------------------
# Workers


class _PipeAction:
    """An `Action` sent back over a pipe (the runtime's type does not pickle)."""

    def __init__(self, values: np.ndarray, gripper_prob: float, latency_ms: float, warnings: List[str]):
        self._values = values
        self.gripper = float(values[6])
        self.gripper_prob = gripper_prob
        self.latency_ms = latency_ms
        self.warnings = warnings

    @property
    def arm(self) -> np.ndarray:
        return self._values[:6].copy()

    def as_array(self) -> np.ndarray:
        return self._values.copy()


def _camera_tuple(cam: Any) -> Tuple:
    return (np.asarray(cam.extrinsic, np.float64), np.asarray(cam.intrinsic, np.float64), int(cam.width), int(cam.height))


class _PipePolicy:
    """A worker's robot on the evaluator's in-process policy: `step` and `reset` over a pipe."""

    def __init__(self, conn: Any):
        self.conn = conn

    def step(self, rgb_static, rgb_gripper, calib_static, calib_gripper, robot_obs, instruction):
        self.conn.send(("step", (rgb_static, rgb_gripper, _camera_tuple(calib_static), _camera_tuple(calib_gripper), robot_obs, instruction)))
        reply = self.conn.recv()
        if reply[0] == "error":
            _, kind, message = reply
            raise (ValueError if kind in ("ValueError", "TypeError") else RuntimeError)(f"{kind}: {message}")
        return reply[1]

    def reset(self) -> None:
        # In order with this robot's steps (one pipe); no reply needed.
        self.conn.send(("reset",))


@dataclass
class _WorkerSpec:
    """What a worker needs, picklable: the factories pickled by reference (`pickle.dumps`),
    the policy (None: the pipe; else (host, port) of a server), the harness options."""

    factories: bytes
    server: Optional[Tuple[str, int]]
    api_key: Optional[str]
    ep_len: int
    seed: int
    tcp_rel: bool
    sys_path: List[str]
    client_timeout: float = 600.0


class _Worker:
    """A worker's state: its environment (rebuilt after a chain that raised), the model over its
    policy, the harness."""

    def __init__(self, spec: _WorkerSpec, conn: Any = None):
        for p in reversed(spec.sys_path):
            if p not in sys.path:
                sys.path.insert(0, p)
        self.spec = spec
        self.env_factory, harness_factory = pickle.loads(spec.factories)
        self.harness = harness_factory()
        if spec.server is None:
            policy: Any = _PipePolicy(conn)
        else:
            from ..client import PolicyClient

            policy = PolicyClient(spec.server[0], spec.server[1], api_key=spec.api_key, timeout=spec.client_timeout)
        self.policy = _TimedPolicy(policy, defer_reset=spec.server is not None)
        self.env = None
        self.model = None

    def run(self, chain: Dict[str, Any]) -> Dict[str, Any]:
        from . import RoboUniViewModel

        if self.env is None:
            try:
                self.env = self.env_factory()
            except Exception as e:
                result = _failed_result(chain, self.spec.seed, f"environment: {type(e).__name__}: {e}")
                result["traceback"] = traceback.format_exc(limit=8)
                return result
            self.model = RoboUniViewModel(self.policy, self.env, physics=getattr(self.env, "physics", None), tcp_rel=self.spec.tcp_rel)
        result = run_chain(self.env, self.model, self.harness, chain, ep_len=self.spec.ep_len, seed=self.spec.seed)
        if "error" in result:
            # Its state is unknown: the next chain gets a fresh environment.
            with contextlib.suppress(Exception):
                close = getattr(self.env, "close", None)
                if callable(close):
                    close()
            self.env = None
        return result


def _worker_main(robot: int, conn: Any, spec: _WorkerSpec) -> None:
    """A worker process: builds its worker, says ready, then runs the chains it is sent."""
    try:
        worker = _Worker(spec, conn)
    except Exception as e:
        with contextlib.suppress(Exception):
            conn.send(("failed", f"{type(e).__name__}: {e}", traceback.format_exc(limit=8)))
        return
    try:
        conn.send(("ready",))
        while True:
            msg = conn.recv()
            if msg[0] == "stop":
                return
            conn.send(("result", worker.run(msg[1])))
    except (EOFError, OSError, KeyboardInterrupt):
        return


def _action_reply(result: Any) -> Tuple:
    if isinstance(result, BaseException):
        return ("error", type(result).__name__, str(result))
    return (
        "action",
        _PipeAction(np.asarray(result.as_array(), np.float32), float(result.gripper_prob), float(result.latency_ms), list(result.warnings)),
    )


class _Progress:
    """tqdm's bar (chains done, ETA, the running success rates), or nothing without tqdm."""

    def __init__(self, total: int, initial: int, enabled: bool):
        self.bar = None
        self.lengths: List[int] = []
        if not enabled:
            return
        try:
            from tqdm.auto import tqdm
        except ImportError:
            print("robouniview.calvin.evaluate: install tqdm for a progress bar", file=sys.stderr)
            return
        self.bar = tqdm(total=total, initial=initial, unit="chain", dynamic_ncols=True, smoothing=0.05)

    def update(self, result: Dict[str, Any]) -> None:
        self.lengths.append(int(result["length"]))
        if self.bar is not None:
            sr = count_success(self.lengths)
            self.bar.set_description(" ".join(f"{i + 1}/5: {v * 100:.1f}%" for i, v in enumerate(sr)))
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _run_processes(
    chains: List[Dict[str, Any]],
    spec: _WorkerSpec,
    workers: int,
    policy: Any,
    max_batch: int,
    batch_wait_s: float,
    on_result: Callable[[Dict[str, Any]], None],
    max_retries: int,
    start_method: str,
    chain_timeout_s: Optional[float] = None,
) -> None:
    """N worker processes; in pipe mode the policy's steps are batched here. A worker still on
    its chain after `chain_timeout_s` is killed, its chain written as failed."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    from .._robouniview import Camera

    ctx = mp.get_context(start_method)
    todo = collections.deque(chains)
    conns: Dict[int, Any] = {}
    procs: Dict[int, Any] = {}
    idle: set = set()
    running: Dict[int, Dict[str, Any]] = {}
    retries: collections.Counter = collections.Counter()
    starting: set = set()
    started: Dict[int, float] = {}  # when each running chain was sent (time.monotonic)

    def spawn(robot: int) -> None:
        parent, child = ctx.Pipe()
        p = ctx.Process(target=_worker_main, args=(robot, child, spec), daemon=True, name=f"calvin-worker-{robot}")
        p.start()
        child.close()
        conns[robot], procs[robot] = parent, p
        starting.add(robot)

    def lost(robot: int, why: str) -> None:
        """A worker is gone: its chain back into the queue (or failed), a new worker."""
        with contextlib.suppress(Exception):
            conns.pop(robot).close()
        proc = procs.pop(robot)
        proc.join(timeout=5)
        idle.discard(robot)
        starting.discard(robot)
        started.pop(robot, None)
        chain = running.pop(robot, None)
        if chain is not None:
            retries[chain["chain"]] += 1
            if retries[chain["chain"]] > max_retries:
                on_result(_failed_result(chain, spec.seed, f"worker {robot}: {why}, {retries[chain['chain']]} times on this chain"))
            else:
                print(f"robouniview.calvin.evaluate: worker {robot} {why}; chain {chain['chain']} runs again", file=sys.stderr)
                todo.appendleft(chain)
        if todo or running:
            spawn(robot)

    def hung(robot: int) -> None:
        """A worker past chain_timeout_s on its chain: killed (it may not answer a stop), its
        chain failed, a new worker in its place."""
        nonlocal steps
        chain = running.pop(robot)
        started.pop(robot, None)
        proc = procs.pop(robot)
        proc.kill()
        proc.join(timeout=5)
        with contextlib.suppress(Exception):
            conns.pop(robot).close()
        idle.discard(robot)
        starting.discard(robot)
        steps = [(r, a) for r, a in steps if r != robot]
        print(f"robouniview.calvin.evaluate: worker {robot} hung on chain {chain['chain']} (over {chain_timeout_s:g} s); killed", file=sys.stderr)
        on_result(_failed_result(chain, spec.seed, _timeout_error(chain_timeout_s, f"worker {robot}")))
        if todo or running:
            spawn(robot)

    def check_timeouts() -> None:
        if chain_timeout_s:
            now = time.monotonic()
            for robot in [r for r, t in started.items() if now - t > chain_timeout_s]:
                hung(robot)

    for r in range(workers):
        spawn(r)
    steps: List[Tuple[int, Tuple]] = []

    def handle(ready: List[Any]) -> None:
        """One message from each ready worker."""
        for conn in ready:
            robot = next((r for r, c in conns.items() if c is conn), None)
            if robot is None:
                continue
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                lost(robot, f"exited (exit code {procs[robot].exitcode})")
                continue
            kind = msg[0]
            if kind == "ready":
                starting.discard(robot)
                idle.add(robot)
            elif kind == "failed":
                raise RuntimeError(f"worker {robot} could not start: {msg[1]}\n{msg[2]}")
            elif kind == "result":
                running.pop(robot, None)
                started.pop(robot, None)
                idle.add(robot)
                on_result(msg[1])
            elif kind == "reset":
                if policy is not None:
                    policy.reset_robot(robot)
            elif kind == "step":
                steps.append((robot, msg[1]))

    try:
        while todo or running:
            for robot in sorted(idle):
                if not todo:
                    break
                chain = todo.popleft()
                try:
                    conns[robot].send(("chain", chain))
                except (OSError, ValueError):
                    todo.appendleft(chain)
                    lost(robot, "closed its pipe")
                    continue
                idle.discard(robot)
                running[robot] = chain
                started[robot] = time.monotonic()
            if not todo and not running:
                break
            handle(wait(list(conns.values()), timeout=1.0))
            check_timeouts()
            if not steps or policy is None:
                continue
            # Wait (up to batch_wait) for the steps of the other robots running a chain.
            deadline = time.perf_counter() + batch_wait_s
            while len(steps) < max_batch:
                stepping = {r for r, _ in steps}
                others = [conns[r] for r in running if r not in stepping and r in conns]
                left = deadline - time.perf_counter()
                if not others or left <= 0:
                    break
                handle(wait(others, timeout=left))
            while steps:
                batch, steps = steps[:max_batch], steps[max_batch:]
                requests = [(robot, rs, rg, Camera(*cs), Camera(*cg), obs, instr) for robot, (rs, rg, cs, cg, obs, instr) in batch]
                for (robot, _), result in zip(batch, policy.step_batch(requests)):
                    try:
                        conns[robot].send(_action_reply(result))
                    except (OSError, ValueError, KeyError):
                        pass  # its worker is gone: noticed at its next read
    finally:
        for robot, conn in conns.items():
            with contextlib.suppress(Exception):
                conn.send(("stop",))
        for robot, p in procs.items():
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)


# --------------------------------------------------------------------------------------------
# Ray


class _PolicyServerActor:
    """`robouniview serve` on this actor's node (one per GPU: the actor is created with
    num_gpus=1), on the node's address with an API key; `address()` gives (host, port)."""

    def __init__(self, weights: str, binary: str, serve_args: List[str], api_key: str, host: Optional[str]):
        import ray

        self.host = host or ray.util.get_node_ip_address()
        env = dict(os.environ, ROBOUNIVIEW_API_KEY=api_key)
        cmd = [binary, "serve", "--weights", weights, "--host", self.host, "--port", "0", *serve_args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
        self.port = None
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith("listening on ws://"):
                self.port = int(line.split()[2].rsplit(":", 1)[1])
                break
        if self.port is None:
            raise RuntimeError(f"robouniview serve exited ({self.proc.wait()}) before listening: {' '.join(cmd)}")

    def address(self) -> Tuple[str, int]:
        return (self.host, self.port)

    def stop(self) -> None:
        self.proc.terminate()
        with contextlib.suppress(Exception):
            self.proc.wait(timeout=30)


class _EnvWorkerActor:
    """A Ray actor running chains on its own environment through its policy server."""

    def __init__(self, spec: _WorkerSpec):
        self.worker = _Worker(spec)

    def ready(self) -> bool:
        """Answers once the actor is built (its first chain's time starts after it)."""
        return True

    def run(self, chain: Dict[str, Any]) -> Dict[str, Any]:
        return self.worker.run(chain)


def _find_binary(binary: Optional[str]) -> str:
    import shutil

    b = binary or os.environ.get("ROBOUNIVIEW_BIN") or shutil.which("robouniview")
    if not b:
        raise FileNotFoundError("the robouniview binary (for the policy servers): pass binary=, set ROBOUNIVIEW_BIN, or put it on PATH")
    return b


def _run_ray(
    chains: List[Dict[str, Any]],
    spec: _WorkerSpec,
    workers: int,
    weights: Optional[str],
    servers: Optional[List[Tuple[str, int]]],
    num_servers: Optional[int],
    gpus_per_server: Optional[float],
    serve_args: List[str],
    server_host: Optional[str],
    binary: Optional[str],
    worker_cpus: float,
    on_result: Callable[[Dict[str, Any]], None],
    max_retries: int,
    chain_timeout_s: Optional[float] = None,
) -> None:
    import ray

    if not ray.is_initialized():
        ray.init(address=os.environ.get("RAY_ADDRESS") or None)
    server_actors = []
    if servers is None:
        if weights is None:
            raise ValueError("ray: weights= (one server per GPU) or servers= (running robouniview serve endpoints)")
        gpus = ray.cluster_resources().get("GPU", 0)
        if gpus_per_server is None:
            gpus_per_server = 1.0 if gpus >= 1 else 0.0
        if num_servers is None:
            num_servers = max(1, int(gpus // gpus_per_server)) if gpus_per_server else 1
        api_key = spec.api_key or secrets.token_urlsafe(24)
        spec.api_key = api_key
        cls = ray.remote(num_gpus=gpus_per_server, num_cpus=0)(_PolicyServerActor)
        bin_path = _find_binary(binary)
        server_actors = [cls.remote(str(Path(weights).resolve()), bin_path, serve_args, api_key, server_host) for _ in range(num_servers)]
        servers = ray.get([a.address.remote() for a in server_actors])
    actor_cls = ray.remote(num_cpus=worker_cpus, max_restarts=0)(_EnvWorkerActor)

    actors: Dict[int, Any] = {}
    starting: Dict[Any, int] = {}  # the `ready` call of each actor being built -> its worker
    start_failures: collections.Counter = collections.Counter()

    def make(i: int) -> None:
        """A new actor for worker i; it gets chains once its `ready` answers, so that a chain's
        time (chain_timeout_s) does not count the actor's start, as in worker processes."""
        s = _WorkerSpec(**{**spec.__dict__, "server": tuple(servers[i % len(servers)])})
        actors[i] = actor_cls.remote(s)
        starting[actors[i].ready.remote()] = i

    for i in range(workers):
        make(i)
    todo = collections.deque(chains)
    inflight: Dict[Any, Tuple[int, Dict[str, Any]]] = {}
    sent: Dict[Any, float] = {}  # when each chain in flight was sent (time.monotonic)
    retries: collections.Counter = collections.Counter()
    try:
        while todo or inflight:
            busy = {i for i, _ in inflight.values()} | set(starting.values())
            for i in actors:
                if i not in busy and todo:
                    chain = todo.popleft()
                    ref = actors[i].run.remote(chain)
                    inflight[ref], sent[ref] = (i, chain), time.monotonic()
            wait_s = None
            if chain_timeout_s and sent:
                wait_s = max(0.0, min(sent.values()) + chain_timeout_s - time.monotonic())
            done, _ = ray.wait(list(inflight) + list(starting), num_returns=1, timeout=wait_s)
            for ref in done:
                if ref in starting:
                    i = starting.pop(ref)
                    try:
                        ray.get(ref)
                    except ray.exceptions.RayActorError as e:
                        start_failures[i] += 1
                        if start_failures[i] > max_retries:
                            raise RuntimeError(f"ray worker {i} could not start ({start_failures[i]} times): {e}") from e
                        make(i)
                    continue
                i, chain = inflight.pop(ref)
                sent.pop(ref)
                try:
                    on_result(ray.get(ref))
                except ray.exceptions.RayActorError as e:
                    retries[chain["chain"]] += 1
                    if retries[chain["chain"]] > max_retries:
                        on_result(_failed_result(chain, spec.seed, f"ray worker {i} died: {e}"))
                    else:
                        todo.appendleft(chain)
                    make(i)
            if chain_timeout_s:
                now = time.monotonic()
                for ref in [r for r, t in sent.items() if now - t > chain_timeout_s]:
                    i, chain = inflight.pop(ref)
                    sent.pop(ref)
                    with contextlib.suppress(Exception):
                        ray.kill(actors[i])
                    print(f"robouniview.calvin.evaluate: ray worker {i} hung on chain {chain['chain']} (over {chain_timeout_s:g} s); killed", file=sys.stderr)
                    on_result(_failed_result(chain, spec.seed, _timeout_error(chain_timeout_s, f"ray worker {i}")))
                    make(i)
    finally:
        for a in actors.values():
            with contextlib.suppress(Exception):
                ray.kill(a)
        for a in server_actors:
            with contextlib.suppress(Exception):
                ray.get(a.stop.remote(), timeout=30)
            with contextlib.suppress(Exception):
                ray.kill(a)


# --------------------------------------------------------------------------------------------
# The entry point


def evaluate(
    *,
    weights: Optional[str] = None,
    policy: Any = None,
    server: Optional[Tuple[str, int]] = None,
    api_key: Optional[str] = None,
    env_factory: Optional[Callable[[], Any]] = None,
    harness: Any = None,
    harness_factory: Optional[Callable[[], Any]] = None,
    sequences: Optional[Sequence[Tuple[Dict[str, Any], Sequence[str]]]] = None,
    num_sequences: int = NUM_SEQUENCES,
    ep_len: int = EP_LEN,
    workers: int = 1,
    out: "Optional[os.PathLike[str] | str]" = None,
    tcp_rel: Any = "auto",
    max_batch: Optional[int] = None,
    batch_wait_ms: float = 2.0,
    seed: int = 0,
    progress: bool = True,
    max_retries: int = 2,
    start_method: str = "spawn",
    ray: bool = False,
    ray_servers: Optional[List[Tuple[str, int]]] = None,
    num_servers: Optional[int] = None,
    gpus_per_server: Optional[float] = None,
    serve_args: Sequence[str] = (),
    server_host: Optional[str] = None,
    binary: Optional[str] = None,
    worker_cpus: float = 1.0,
    policy_options: Optional[Dict[str, Any]] = None,
    chain_timeout_s: Optional[float] = CHAIN_TIMEOUT_S,
) -> Summary:
    """Run the CALVIN long-horizon evaluation; returns the `Summary` (its `table()` is the
    paper's table) of every chain in `out`, resumed ones included.

    The policy, one of:
    - `weights`: loaded here with `max_robots` = workers and `max_batch` (default: workers), or
      by one `robouniview serve` per GPU with `ray=True`;
    - `policy`: a `robouniview.Policy` already loaded with `max_robots` >= workers (its
      `max_batch` is used unless `max_batch` is given);
    - `server`: (host, port) of `robouniview serve` (`api_key` for one started with --api-key).

    The harness: `harness_factory` (a picklable callable run in each worker; default
    `CalvinHarness`), and the chains: `sequences` (a list of (initial_state, subtasks)) or the
    harness's `sequences(num_sequences)`. `env_factory`: a picklable callable building the
    environment in a worker (`CalvinEnvFactory(dataset)` for CALVIN). `tcp_rel`: True/False, or
    "auto" (the authors' rule: `tcp` in the weight file's name; False for a policy or server).
    `seed`: the per-chain seeds' base (`chain_seed`). `chain_timeout_s`: a worker still on one
    chain after this long (a hung simulator) is killed and replaced, and the chain is written as
    failed with a timeout error and not run again (default CHAIN_TIMEOUT_S, an hour; None or 0:
    no limit)."""
    t_start = time.perf_counter()
    if env_factory is None:
        raise ValueError("evaluate: env_factory= is required (CalvinEnvFactory(dataset) for CALVIN's environment)")
    if workers < 1:
        raise ValueError(f"evaluate: workers must be at least 1, got {workers}")
    if ep_len < 1:
        raise ValueError(f"evaluate: ep_len must be at least 1, got {ep_len}")
    if chain_timeout_s is not None and not chain_timeout_s >= 0:
        raise ValueError(f"evaluate: chain_timeout_s must be None or at least 0, got {chain_timeout_s}")
    chosen = [n for n, v in (("weights", weights), ("policy", policy), ("server", server)) if v is not None]
    if ray and server is not None:
        ray_servers = ray_servers or [server]
        chosen = ["server"]
    if len(chosen) != 1 and not (ray and ray_servers):
        raise ValueError(f"evaluate: give exactly one of weights=, policy=, server= (got {', '.join(chosen) or 'none'})")
    if tcp_rel == "auto":
        tcp_rel = weights is not None and "tcp" in os.fspath(weights)
    if not isinstance(tcp_rel, bool):
        raise ValueError(f"evaluate: tcp_rel must be True, False or 'auto', got {tcp_rel!r}")
    harness_factory = harness_factory or CalvinHarness
    if sequences is None:
        h = harness if harness is not None else harness_factory()
        sequences = h.sequences(num_sequences)
    chains = [
        {"chain": i, "initial_state": dict(state), "sequence": list(seq)}
        for i, (state, seq) in enumerate(sequences)
    ]
    out_path = Path(out) if out is not None else None
    done = load_results(out_path) if out_path is not None else {}
    for i, r in done.items():
        if i >= len(chains) or list(r["sequence"]) != chains[i]["sequence"]:
            raise ValueError(
                f"{out_path}: chain {i} in the file is {r['sequence']}, this evaluation's is "
                f"{chains[i]['sequence'] if i < len(chains) else 'absent'}: a results file of another evaluation"
            )
    todo = [c for c in chains if c["chain"] not in done]
    results = dict(done)
    spec = _WorkerSpec(
        factories=pickle.dumps((env_factory, harness_factory)),
        server=None,
        api_key=api_key,
        ep_len=ep_len,
        seed=seed,
        tcp_rel=tcp_rel,
        sys_path=[p for p in sys.path if p],
    )
    file = _ResultsFile(out_path)
    bar = _Progress(len(chains), len(done), progress)
    ran = 0

    def on_result(r: Dict[str, Any]) -> None:
        nonlocal ran
        ran += 1
        results[r["chain"]] = r
        file.write(r)
        bar.update(r)

    try:
        if todo and ray:
            servers = ray_servers
            _run_ray(
                todo, spec, workers, weights, servers, num_servers, gpus_per_server, list(serve_args), server_host, binary,
                worker_cpus, on_result, max_retries, chain_timeout_s,
            )  # fmt: skip
        elif todo:
            loaded = None
            if server is not None:
                spec.server = (str(server[0]), int(server[1]))
            else:
                if weights is not None:
                    from .._robouniview import Policy

                    mb = max_batch or workers
                    loaded = policy = Policy(weights, max_robots=workers, max_batch=mb, **(policy_options or {}))
                if policy.max_robots < workers:
                    raise ValueError(f"evaluate: the policy has {policy.max_robots} robot slots (max_robots) for {workers} workers")
            mb = max_batch or (policy.max_batch if policy is not None else 1)
            try:
                _run_processes(
                    todo, spec, workers, policy if server is None else None, mb, batch_wait_ms / 1e3, on_result, max_retries,
                    start_method, chain_timeout_s,
                )  # fmt: skip
            finally:
                del loaded
    finally:
        bar.close()
        file.close()
    return _summary(results.values(), ran=ran, wall_s=time.perf_counter() - t_start)


def _import_object(spec: str) -> Any:
    """`module:attribute` (e.g. `mypackage.envs:make_env`)."""
    import importlib

    module, _, attr = spec.partition(":")
    if not module or not attr:
        raise ValueError(f"expected module:attribute, got {spec!r}")
    obj = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m robouniview.calvin.evaluate",
        description="CALVIN's long-horizon evaluation with N environment workers through one batched policy (docs/calvin.md).",
    )
    pol = ap.add_argument_group("the policy (one of)")
    pol.add_argument("--weights", help="weight file: loaded here (max_robots = max_batch = workers), or one server per GPU with --ray")
    pol.add_argument("--server", help="HOST:PORT of a running `robouniview serve`")
    pol.add_argument("--api-key", help="the server's API key (default: $ROBOUNIVIEW_API_KEY)")
    env = ap.add_argument_group("the environment (one of)")
    env.add_argument("--dataset", help="CALVIN dataset folder (make_env: its validation/.hydra/merged_config.yaml)")
    env.add_argument("--scene", help="no dataset: calvin_env's own configuration with this scene (calvin_scene_D)")
    env.add_argument("--env", help="module:callable building the environment in each worker")
    ap.add_argument("--harness", help="module:callable building the harness pieces (default: calvin_agent's)")
    ap.add_argument("--sequences", help="a JSON file of [initial_state, [subtasks]] pairs instead of get_sequences")
    ap.add_argument("--num-sequences", type=int, default=NUM_SEQUENCES)
    ap.add_argument("--ep-len", type=int, default=EP_LEN)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default="calvin_results.jsonl", help="one JSON line per chain; resumed when it exists")
    ap.add_argument("--tcp-rel", choices=["auto", "on", "off"], default="auto", help="auto: on when the weight file's name contains 'tcp' (the authors' rule)")
    ap.add_argument("--max-batch", type=int, help="steps run as one batch (default: workers)")
    ap.add_argument("--batch-wait-ms", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chain-timeout-s", type=float, default=CHAIN_TIMEOUT_S,
                    help=f"a worker still on one chain after this long is killed and the chain written as failed (default {CHAIN_TIMEOUT_S:g}; 0: no limit)")  # fmt: skip
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--backend", help="the in-process policy's backend (auto, vulkan, gl, metal, dx12)")
    ap.add_argument("--adapter", help="the in-process policy's adapter (substring of its name)")
    ap.add_argument("--weights-f16", action="store_true")
    rg = ap.add_argument_group("Ray")
    rg.add_argument("--ray", action="store_true", help="workers as Ray actors, one policy server per GPU (RAY_ADDRESS: the cluster)")
    rg.add_argument("--num-servers", type=int)
    rg.add_argument("--gpus-per-server", type=float)
    rg.add_argument("--worker-cpus", type=float, default=1.0)
    rg.add_argument("--binary", help="the robouniview binary on the nodes (default: $ROBOUNIVIEW_BIN or PATH)")
    rg.add_argument("--serve-arg", action="append", default=[], help="an argument for each `robouniview serve` (repeat)")
    args = ap.parse_args(argv)

    if sum(x is not None for x in (args.dataset, args.scene, args.env)) != 1:
        ap.error("give one of --dataset, --scene, --env")
    env_factory = _import_object(args.env) if args.env else CalvinEnvFactory(args.dataset, scene=args.scene or "calvin_scene_D")
    harness_factory = _import_object(args.harness) if args.harness else None
    sequences = None
    if args.sequences:
        with open(args.sequences, "r", encoding="utf-8") as f:
            sequences = [(dict(s), list(q)) for s, q in json.load(f)]
    server = None
    if args.server:
        host, _, port = args.server.rpartition(":")
        if not host or not port.isdigit():
            ap.error(f"--server: expected HOST:PORT, got {args.server!r}")
        server = (host, int(port))
    options = {k: v for k, v in (("backend", args.backend), ("adapter", args.adapter)) if v}
    if args.weights_f16:
        options["weights_f16"] = True
    summary = evaluate(
        weights=args.weights,
        server=server,
        api_key=args.api_key,
        env_factory=env_factory,
        harness_factory=harness_factory,
        sequences=sequences,
        num_sequences=args.num_sequences,
        ep_len=args.ep_len,
        workers=args.workers,
        out=args.out,
        tcp_rel={"auto": "auto", "on": True, "off": False}[args.tcp_rel],
        max_batch=args.max_batch,
        batch_wait_ms=args.batch_wait_ms,
        seed=args.seed,
        progress=not args.no_progress,
        ray=args.ray,
        num_servers=args.num_servers,
        gpus_per_server=args.gpus_per_server,
        worker_cpus=args.worker_cpus,
        binary=args.binary,
        serve_args=args.serve_arg,
        policy_options=options or None,
        chain_timeout_s=args.chain_timeout_s,
    )
    print(summary.table())
    print(f"{summary.ran} chains run now, {summary.chains - summary.ran} from {args.out}; results: {args.out}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (ImportError, ValueError, FileNotFoundError, PermissionError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
