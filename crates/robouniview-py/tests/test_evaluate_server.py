"""`robouniview.calvin.evaluate` through a `robouniview serve` endpoint started with an API key
(one connection per worker, the server's robot slots), and across a 2-worker Ray local cluster:
per-chain results identical to the sequential run through the same server. Also
`PolicyClient`'s API key (missing, wrong, right). Needs the binary (ROBOUNIVIEW_BIN, as
test_server.py); the Ray test needs `ray` (skipped without it, or with ROBOUNIVIEW_TEST_RAY=0;
about 20 s: the local cluster's start)."""

import os
import subprocess
import threading

import pytest

from robouniview.calvin.evaluate import chain_outcome, evaluate
from conftest import WEIGHTS
from standin_calvin import StandInHarness, make_standin_env

pytest.importorskip("websockets")
pytest.importorskip("msgpack")
from robouniview.client import PolicyClient  # noqa: E402

BIN = os.environ.get("ROBOUNIVIEW_BIN")
if not BIN or not os.path.exists(BIN):
    pytest.skip("ROBOUNIVIEW_BIN (the robouniview binary) is not set", allow_module_level=True)

KEY = "test-key-7f3a"
EP_LEN = 5
CHAINS = 4


@pytest.fixture(scope="module")
def server():
    """One server for the module: max-batch 1, so each robot's steps are bit-identical to
    stepping alone whatever the others do."""
    env = dict(os.environ, ROBOUNIVIEW_API_KEY=KEY)
    proc = subprocess.Popen(
        [BIN, "serve", "--weights", str(WEIGHTS), "--host", "127.0.0.1", "--port", "0", "--max-batch", "1", "--max-robots", "8"],
        stdout=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    lines = []
    port = None
    timer = threading.Timer(180, proc.kill)
    timer.start()
    try:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("listening on ws://"):
                port = int(line.split()[2].rsplit(":", 1)[1])
                break
    finally:
        timer.cancel()
    if port is None:
        proc.kill()
        pytest.fail(f"the server did not start: {''.join(lines)}")
    threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
    yield ("127.0.0.1", port)
    proc.terminate()
    proc.wait(timeout=30)


def test_client_api_key(server, monkeypatch):
    monkeypatch.delenv("ROBOUNIVIEW_API_KEY", raising=False)
    with pytest.raises(PermissionError, match="missing"):
        PolicyClient(*server, timeout=30)
    with pytest.raises(PermissionError, match="wrong"):
        PolicyClient(*server, timeout=30, api_key="nope")
    with PolicyClient(*server, timeout=30, api_key=KEY) as c:
        assert c.metadata["protocol"] == "robouniview-ws/1"
    monkeypatch.setenv("ROBOUNIVIEW_API_KEY", KEY)
    with PolicyClient(*server, timeout=30) as c:  # the key from the environment
        assert c.robot_id >= 0


def outcomes(results):
    return [chain_outcome(r) for r in sorted(results, key=lambda r: r["chain"])]


@pytest.fixture(scope="module")
def sequential(server):
    seqs = StandInHarness().sequences(CHAINS)
    s = evaluate(server=server, api_key=KEY, env_factory=make_standin_env, harness_factory=StandInHarness,
                 sequences=seqs, ep_len=EP_LEN, workers=1, progress=False)  # fmt: skip
    return seqs, s


def test_workers_through_the_server(server, sequential):
    seqs, ref = sequential
    assert ref.ran == CHAINS and not ref.errors
    s = evaluate(server=server, api_key=KEY, env_factory=make_standin_env, harness_factory=StandInHarness,
                 sequences=seqs, ep_len=EP_LEN, workers=3, progress=False)  # fmt: skip
    assert outcomes(s.results) == outcomes(ref.results)
    # The server's round trips are counted apart from the environment and the evaluator.
    t = s.results[0]["timing"]
    assert t["policy_s"] > 0 and t["server_s"] > 0 and t["policy_s"] >= t["server_s"]


@pytest.mark.skipif(os.environ.get("ROBOUNIVIEW_TEST_RAY", "1") == "0", reason="ROBOUNIVIEW_TEST_RAY=0")
def test_ray_local_cluster(server, sequential, tmp_path):
    ray = pytest.importorskip("ray")
    seqs, ref = sequential
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1")
    try:
        s = evaluate(server=server, api_key=KEY, ray=True, env_factory=make_standin_env, harness_factory=StandInHarness,
                     sequences=seqs, ep_len=EP_LEN, workers=2, out=tmp_path / "ray.jsonl", progress=False)  # fmt: skip
    finally:
        ray.shutdown()
    assert s.ran == CHAINS
    assert outcomes(s.results) == outcomes(ref.results)
