"""PyBullet's EGL renderer, then `robouniview.Policy(backend="auto")`, in one process (issue 23):
the order that crashed while `auto` initialised wgpu's GL backend (an EGL context beside
PyBullet's; docs/calvin.md, "Loading order"). The environment is set up as calvin_env's
`PlayTableSimEnv` does with `use_egl`: `p.connect(p.DIRECT)`, the EGL plugin from the wheel's
`eglRenderer` module (`p.loadPlugin(path, "_eglRendererPlugin")`), and images from
`getCameraImage(renderer=ER_BULLET_HARDWARE_OPENGL)` of a static and a gripper view (CALVIN's
sizes). Then the policy is loaded, the scene rendered again (the same pixels), the policy stepped
on the rendered images with their own calibrations, and rendered once more (the same pixels).

It runs in a child process, so that a crash (SIGSEGV) fails this test instead of killing pytest;
the child reports each stage it reached, and a fatal signal's Python stack (faulthandler) is in
the failure's output. Skipped only where the pybullet wheel cannot be imported, or where the EGL
plugin does not work on the machine before any policy exists (loadPlugin < 0, or the child dies
or fails while loading it or rendering the first images). One policy load (the child's: a new
process compiles the tiny model's pipelines again); the child starts when collection ends
(`start_early`, conftest), so that its compile overlaps the other tests."""

import atexit
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import pytest

# The child's stages, in order; a crash before "rendered" is the machine's EGL, not the policy.
STAGES = ["connected", "plugin", "rendered", "policy", "rendered_after_load", "stepped", "rendered_after_step"]
PLUGIN_FAILED = 3
CHILD_LIMIT_S = 600  # from the child's start


class _Child:
    proc = None
    out = err = None
    started = 0.0


def start_early() -> None:
    """Starts the child (once): called by conftest when collection ends, or by the test. Its
    output goes to unnamed files (no pipe to fill while nobody reads it)."""
    if _Child.proc is not None:
        return
    import importlib.util

    if importlib.util.find_spec("pybullet") is None:
        return  # the test skips
    from conftest import WEIGHTS

    _Child.out, _Child.err = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")
    # -X faulthandler: a fatal signal prints the Python stack of every thread to stderr.
    cmd = [sys.executable, "-X", "faulthandler", os.path.abspath(__file__), str(WEIGHTS)]
    _Child.proc = subprocess.Popen(cmd, stdout=_Child.out, stderr=_Child.err, text=True)
    _Child.started = time.monotonic()
    atexit.register(lambda p=_Child.proc: p.poll() is None and p.kill())  # an interrupted session


def _child(weights: str) -> None:
    """The child: each stage printed as `STAGE name {json}` once it is done."""
    import importlib.util
    import pkgutil
    import warnings

    import numpy as np
    import pybullet as p
    import pybullet_data

    import robouniview

    def stage(name, **info):
        print(f"STAGE {name} {json.dumps(info)}", flush=True)

    cid = p.connect(p.DIRECT, options="--width=200 --height=200")
    for flag in (p.COV_ENABLE_GUI, p.COV_ENABLE_SEGMENTATION_MARK_PREVIEW, p.COV_ENABLE_DEPTH_BUFFER_PREVIEW, p.COV_ENABLE_RGB_BUFFER_PREVIEW):
        p.configureDebugVisualizer(flag, 0, physicsClientId=cid)
    stage("connected", cid=cid)
    # calvin_env: pkgutil.get_loader("eglRenderer"), else the plugin by name. (pkgutil.get_loader
    # is deprecated from Python 3.12 and gone in 3.14: importlib's find_spec finds the same file.)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        loader = pkgutil.get_loader("eglRenderer") if hasattr(pkgutil, "get_loader") else None
    path = loader.get_filename() if loader else None
    if path is None:
        spec = importlib.util.find_spec("eglRenderer")
        path = spec.origin if spec else None
    plugin = p.loadPlugin(path, "_eglRendererPlugin", physicsClientId=cid) if path else p.loadPlugin("eglRendererPlugin", physicsClientId=cid)
    if plugin < 0:
        print(f"loadPlugin({path or 'eglRendererPlugin'}) returned {plugin}", flush=True)
        sys.exit(PLUGIN_FAILED)
    stage("plugin", plugin=plugin, path=path)

    p.setAdditionalSearchPath(pybullet_data.getDataPath())
    p.loadURDF("plane.urdf", physicsClientId=cid)
    robot = p.loadURDF("kuka_iiwa/model.urdf", [0.0, 0.0, 0.0], useFixedBase=True, physicsClientId=cid)
    p.loadURDF("cube_small.urdf", [0.5, 0.1, 0.05], physicsClientId=cid)
    for j, q in enumerate([0.3, -0.5, 0.2, 1.1, -0.4, 0.7, 0.1]):
        p.resetJointState(robot, j, q, physicsClientId=cid)
    # CALVIN's sizes and fields of view: the static camera 200 x 200 (fov 10 there; 40 here, to
    # see the robot from 2.5 m), the gripper camera 84 x 84 (fov 75).
    views = {
        "static": (p.computeViewMatrix([1.8, -1.2, 1.3], [0.2, 0.0, 0.4], [0.0, 0.0, 1.0]), 40.0, 200),
        "gripper": (p.computeViewMatrix([0.6, 0.4, 0.6], [0.5, 0.1, 0.0], [0.0, 0.0, 1.0]), 75.0, 84),
    }

    def render():
        out = {}
        for name, (view, fov, size) in views.items():
            proj = p.computeProjectionMatrixFOV(fov, 1.0, 0.01, 10.0)
            w, h, rgba = p.getCameraImage(size, size, view, proj, renderer=p.ER_BULLET_HARDWARE_OPENGL, physicsClientId=cid)[:3]
            out[name] = np.reshape(np.asarray(rgba, np.uint8), (h, w, 4))[:, :, :3].copy()
        return out

    # The plugin's first frames differ from the later ones (on Mesa 22.3.6's llvmpipe the third
    # render of the static view changes 3036 values, then every render is the same): render until
    # two rounds agree, and compare with that.
    rounds = [render()]
    while len(rounds) < 8 and not (len(rounds) >= 3 and all(np.array_equal(rounds[-1][k], rounds[-2][k]) for k in views)):
        rounds.append(render())
    first = rounds[-1]
    settled = all(np.array_equal(first[k], rounds[-2][k]) for k in views)
    assert settled, f"the EGL renderer's images still change after {len(rounds)} rounds"
    spread = {k: float(v.std()) for k, v in first.items()}
    assert all(s > 1.0 for s in spread.values()), f"a blank image: pixel standard deviations {spread}"
    stage("rendered", rounds=len(rounds), std=spread)

    policy = robouniview.Policy(weights, backend="auto")
    stage("policy", adapter={k: str(v) for k, v in policy.adapter.items()})

    def same_as_first(images, when):
        for k in images:
            diff = int(np.count_nonzero(images[k] != first[k]))
            assert diff == 0, f"{when}: {diff} values of the {k} image differ from the first render"

    same_as_first(render(), "after the policy's load")
    stage("rendered_after_load")

    obs = np.full(15, 0.1, np.float32)
    obs[14] = 1.0
    cams = {k: robouniview.Camera.from_calvin(view, fov, size, size) for k, (view, fov, size) in views.items()}
    a = policy.step(first["static"], first["gripper"], cams["static"], cams["gripper"], obs, "push the block to the left")
    values = a.as_array()
    assert values.shape == (7,) and np.all(np.isfinite(values)) and values[6] in (-1.0, 1.0), values
    stage("stepped", action=[float(v) for v in values])

    same_as_first(render(), "after a step")
    stage("rendered_after_step")
    p.disconnect(cid)


def _signal_name(returncode: int) -> str:
    try:
        return signal.Signals(-returncode).name
    except ValueError:
        return f"signal {-returncode}"


def test_egl_environment_then_auto_policy_renders_and_steps():
    pytest.importorskip("pybullet", reason="the pybullet wheel cannot be imported (scripts/test-python.sh installs pybullet==3.2.7 where a wheel exists)")
    start_early()
    proc = _Child.proc
    timed_out = False
    try:
        proc.wait(timeout=max(1.0, _Child.started + CHILD_LIMIT_S - time.monotonic()))
    except subprocess.TimeoutExpired:
        timed_out = True
        proc.kill()
        proc.wait()
    _Child.out.seek(0)
    _Child.err.seek(0)
    stdout, stderr = _Child.out.read(), _Child.err.read()
    stages = [line.split()[1] for line in stdout.splitlines() if line.startswith("STAGE ")]
    reached = stages[-1] if stages else "start"
    report = f"stages reached: {stages}\n--- stdout\n{stdout}\n--- stderr\n{stderr}"
    print(f"\n{report}")
    if timed_out:
        pytest.fail(f"the child ran past {CHILD_LIMIT_S} s (killed) after stage {reached!r}\n{report}")
    last = " | ".join(out.strip().splitlines()[-1] for out in (stdout, stderr) if out.strip())
    if proc.returncode == PLUGIN_FAILED:
        pytest.skip(f"PyBullet's EGL plugin does not load on this machine: {last}")
    if proc.returncode != 0 and (reached == "start" or STAGES.index(reached) < STAGES.index("rendered")):
        how = f"was killed by {_signal_name(proc.returncode)}" if proc.returncode < 0 else f"failed (exit code {proc.returncode})"
        pytest.skip(f"PyBullet's EGL renderer does not work on this machine: before any policy existed, the child {how} after stage {reached!r} ({last})")
    if proc.returncode < 0:
        pytest.fail(f"the child was killed by {_signal_name(proc.returncode)} after stage {reached!r}\n{report}")
    assert proc.returncode == 0, f"the child failed (exit code {proc.returncode}) after stage {reached!r}\n{report}"
    assert stages == STAGES, report


if __name__ == "__main__":
    _child(sys.argv[1])
