"""`robouniview.calvin.evaluate` through a `robouniview serve` endpoint started with an API key
(conftest's session server: one connection per worker, the server's robot slots), and across a
2-worker Ray local cluster: per-chain results identical to the sequential run through the same
server. Also `PolicyClient`'s API key (missing, wrong, right). Needs the binary
(ROBOUNIVIEW_BIN); the Ray test needs `ray` (skipped without it, or with ROBOUNIVIEW_TEST_RAY=0;
the local cluster's start is about 10 s)."""

import os

import pytest

from robouniview.calvin.evaluate import chain_outcome, evaluate
from conftest import API_KEY as KEY
from conftest import BIN, WEIGHTS
from standin_calvin import StandInHarness, make_standin_env

pytest.importorskip("websockets")
pytest.importorskip("msgpack")
from robouniview.client import PolicyClient  # noqa: E402

EP_LEN = 5
CHAINS = 4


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


@pytest.fixture(scope="module")
def ray_cluster():
    """One local Ray cluster for the module's Ray tests: 2 CPUs (the 2 worker actors), no
    dashboard, on 127.0.0.1."""
    if os.environ.get("ROBOUNIVIEW_TEST_RAY", "1") == "0":
        pytest.skip("ROBOUNIVIEW_TEST_RAY=0")
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1")
    try:
        yield ray
    finally:
        ray.shutdown()


def test_ray_local_cluster(ray_cluster, server, sequential, tmp_path):
    seqs, ref = sequential
    s = evaluate(server=server, api_key=KEY, ray=True, env_factory=make_standin_env, harness_factory=StandInHarness,
                 sequences=seqs, ep_len=EP_LEN, workers=2, out=tmp_path / "ray.jsonl", progress=False)  # fmt: skip
    assert s.ran == CHAINS
    assert outcomes(s.results) == outcomes(ref.results)
