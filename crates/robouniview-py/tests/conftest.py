"""Shared fixtures of the Python tests: the committed tiny policy, its recorded episode, the
episode replay (what `robouniview verify` does with an episode fixture, through the Python API),
and one `robouniview serve` for the session. Every new process compiles the tiny model's
pipelines again (20-50 s of CPU on the software adapter), so the session shares one in-process
policy device (policies loaded with default GPU options share it) and one server process.

Child processes that load a policy start when collection ends, where a selected test needs them
(the session server; a test module's `start_early()`), so that their compiles overlap the
in-process tests, which keep about one of two cores busy while they step.
ROBOUNIVIEW_TEST_EARLY=0 starts each when its test first needs it instead."""

import os
import pathlib
import queue
import subprocess
import threading
import time

import numpy as np
import pytest
from safetensors.numpy import load_file

import robouniview

# Vulkan loaders warn when this is unset; a private mode-700 folder silences them.
if not os.environ.get("XDG_RUNTIME_DIR") or not os.path.isdir(os.environ["XDG_RUNTIME_DIR"]):
    _xdg = pathlib.Path(os.environ.get("TMPDIR", "/tmp")) / f"robouniview-xdg-{os.getuid()}"
    _xdg.mkdir(mode=0o700, exist_ok=True)
    os.environ["XDG_RUNTIME_DIR"] = str(_xdg)

REPO = pathlib.Path(__file__).resolve().parents[3]
FIXTURES = REPO / "tests" / "fixtures"
WEIGHTS = FIXTURES / "policy_tiny.safetensors"
EPISODE = FIXTURES / "episode_tiny.safetensors"
TOKENIZER = REPO / "weights" / "tokenizer_tiny.json"
# The `robouniview` binary of the server tests (scripts/test-python.sh sets ROBOUNIVIEW_BIN).
BIN = pathlib.Path(os.environ.get("ROBOUNIVIEW_BIN") or REPO / "target" / "release" / "robouniview")
API_KEY = "test-key-7f3a"
# From the server's start: long, as it may compile beside other compiles (early start).
SERVER_START_S = 600
EARLY = os.environ.get("ROBOUNIVIEW_TEST_EARLY", "1") != "0"

# The float tolerance of `robouniview verify` with f32 weights: max|got - want| / max|want| per
# step (the worst step counts), see docs/fixtures.md.
REL_TOL = 1e-4


def rel_err(got, want) -> float:
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    return float(np.max(np.abs(got - want)) / max(float(np.max(np.abs(want))), 1e-30))


@pytest.fixture(scope="session")
def policy() -> robouniview.Policy:
    """One loaded tiny policy for the whole session (a load compiles every pipeline); every
    test that steps it starts with reset()."""
    return robouniview.Policy(WEIGHTS)


class _Server:
    """The session's `robouniview serve` process, started once (early, or by the fixture)."""

    proc = None
    lines: "queue.Queue[str]" = queue.Queue()
    started = 0.0

    @classmethod
    def start(cls) -> None:
        if cls.proc is not None or not BIN.exists():
            return
        env = dict(os.environ, ROBOUNIVIEW_API_KEY=API_KEY)
        cmd = [str(BIN), "serve", "--weights", str(WEIGHTS), "--host", "127.0.0.1", "--port", "0", "--max-batch", "1", "--max-robots", "8"]
        cls.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
        cls.started = time.monotonic()
        # Read its output to the end, so that it never blocks on a full pipe.
        threading.Thread(target=lambda: [cls.lines.put(line) for line in cls.proc.stdout], daemon=True).start()


def pytest_collection_finish(session):
    if not EARLY or session.config.option.collectonly:
        return
    if any("server" in getattr(item, "fixturenames", ()) for item in session.items):
        _Server.start()
    modules = {id(m): m for m in (getattr(item, "module", None) for item in session.items) if m is not None}
    for module in modules.values():
        start = getattr(module, "start_early", None)
        if callable(start):
            start()


def pytest_unconfigure(config):
    # A server that no test stopped (an interrupted session).
    if _Server.proc is not None and _Server.proc.poll() is None:
        _Server.proc.kill()


@pytest.fixture(scope="session")
def server():
    """One `robouniview serve` for the session (test_server.py, test_evaluate_server.py): on
    127.0.0.1 and a free port, with an API key (ROBOUNIVIEW_API_KEY), max-batch 1 (each robot's
    steps bit-identical to stepping alone, whatever the other connections do) and 8 robot
    slots. Yields (host, port). Bounded: it must listen within SERVER_START_S of its start, and
    exit 0 within 30 s of SIGTERM."""
    if not BIN.exists():
        pytest.skip(f"no robouniview binary at {BIN} (cargo build --release, or set ROBOUNIVIEW_BIN)")
    _Server.start()
    proc, lines = _Server.proc, _Server.lines
    seen, port = [], None
    deadline = _Server.started + SERVER_START_S
    while port is None:
        try:
            line = lines.get(timeout=1.0)
        except queue.Empty:
            if proc.poll() is not None:
                pytest.fail(f"the server exited ({proc.returncode}) before listening: {''.join(seen)}")
            if time.monotonic() > deadline:
                proc.kill()
                pytest.fail(f"the server did not print its address within {SERVER_START_S} s: {''.join(seen)}")
            continue
        seen.append(line)
        if line.startswith("listening on ws://"):
            port = int(line.split()[2].rsplit(":", 1)[1])
    yield ("127.0.0.1", port)
    proc.terminate()
    assert proc.wait(timeout=30) == 0, "the server did not stop cleanly on SIGTERM"


@pytest.fixture(scope="session")
def episode() -> dict:
    return load_file(str(EPISODE))


class RecordedStep:
    def __init__(self, ep: dict, s: int):
        k = lambda x: ep[f"input.step.{s}.{x}"]  # noqa: E731
        self.rgb_static = k("rgb_static")
        self.rgb_gripper = k("rgb_gripper")
        h, w = self.rgb_static.shape[:2]
        self.calib_static = robouniview.Camera(k("calib.static.extrinsic"), k("calib.static.intrinsic"), w, h)
        h, w = self.rgb_gripper.shape[:2]
        self.calib_gripper = robouniview.Camera(k("calib.gripper.extrinsic"), k("calib.gripper.intrinsic"), w, h)
        self.robot_obs = k("robot_obs")
        self.instruction = bytes(k("instruction")).decode("utf-8")
        self.reset = f"input.step.{s}.reset" in ep and int(k("reset")[0]) == 1
        self.expected_action = ep[f"expected.step.{s}.action"]
        self.expected_gripper_prob = float(ep[f"expected.step.{s}.gripper_prob"][0])


def recorded_steps(ep: dict) -> list:
    return [RecordedStep(ep, s) for s in range(int(ep["input.steps"][0]))]


def synthetic_inputs(seed: int = 0):
    """Images of CALVIN's sizes, CALVIN's static camera and an example gripper pose, a robot
    state with the gripper open."""
    rs = np.random.RandomState(seed)
    obs = np.full(15, 0.1, np.float32)
    obs[14] = -1.0
    return dict(
        rgb_static=rs.randint(0, 256, (200, 200, 3), dtype=np.uint8),
        rgb_gripper=rs.randint(0, 256, (84, 84, 3), dtype=np.uint8),
        calib_static=robouniview.Camera.calvin_static(),
        calib_gripper=robouniview.Camera.example_gripper(),
        robot_obs=obs,
        instruction="open the drawer",
    )
