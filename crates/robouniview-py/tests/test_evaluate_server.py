"""`robouniview.calvin.evaluate` through a `robouniview serve` endpoint started with an API key
(conftest's session server: one connection per worker, the server's robot slots), and on a Ray
local cluster: 2 workers through that server, and the per-GPU path, where evaluate itself starts
one `robouniview serve` per GPU as an actor with num_gpus=1 (one GPU declared on this CPU-only
machine) and assigns the workers to it. Per-chain results identical to the sequential run
through the session server. Also `PolicyClient`'s API key (missing, wrong, right), and a hung
worker actor timed out (chain_timeout_s). Needs the binary (ROBOUNIVIEW_BIN); the Ray tests
need `ray` (skipped without it, or with ROBOUNIVIEW_TEST_RAY=0) and share one local cluster
(its start is about 10 s)."""

import functools
import os
import threading
import time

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
# The Ray per-GPU test's hung chain: far above a chain's time there (at most 25 steps; 1.2-2.8 s
# measured on the software adapter with the machine's load at 5; a worker actor's start does not
# count), well below the hang's own end. The other worker runs the chains meanwhile.
RAY_CHAIN_TIMEOUT_S = 20.0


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
    """One local Ray cluster for the module's Ray tests: 2 CPUs (the 2 worker actors), 1 GPU
    declared (none is there: the policy-server actor's num_gpus=1 needs one to schedule; its
    server runs on whatever adapter the machine has), no dashboard, on 127.0.0.1."""
    if os.environ.get("ROBOUNIVIEW_TEST_RAY", "1") == "0":
        pytest.skip("ROBOUNIVIEW_TEST_RAY=0")
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, num_gpus=1, include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1")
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


def _serve_processes():
    """Process ids of the `robouniview serve` processes of these tests' weight file (Linux:
    /proc), zombies left out."""
    weights = os.fsencode(str(WEIGHTS.resolve()))
    pids = set()
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/cmdline", "rb") as f:
                cmd = f.read().split(b"\0")
            with open(f"/proc/{d}/stat", "rb") as f:
                state = f.read().rsplit(b")", 1)[1].split()[0]
        except OSError:
            continue
        if len(cmd) > 1 and cmd[1] == b"serve" and weights in cmd and state != b"Z":
            pids.add(int(d))
    return pids


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except OSError:
        return False


def test_ray_one_policy_server_per_gpu(ray_cluster, sequential, tmp_path):
    """`evaluate(weights=..., ray=True)`: one policy-server actor per GPU of the cluster (here the
    one declared GPU: one server, started by the actor with a fresh API key, --max-batch 1 so the
    chains are bit-identical to the session server's), the 2 worker actors assigned to it. The
    sequence list starts with a hanging chain (the first chain's state with the stand-in's
    "hang" fault): its worker actor is killed after chain_timeout_s and the chain written as
    failed while the other worker runs on; every other chain as the sequential run. While it
    runs the cluster's GPU is taken (the server actor holds it); after it, the actor's server
    process is gone."""
    if not os.path.isdir("/proc"):
        pytest.skip("the process checks read /proc (Linux)")
    seqs, ref = sequential
    hang = (dict(seqs[0][0], fault="hang"), seqs[0][1])
    marker = tmp_path / "hung"
    before = _serve_processes()
    free_gpus, done = [], threading.Event()

    def watch():
        while not done.wait(0.5):
            free_gpus.append(ray_cluster.available_resources().get("GPU", 0.0))

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    t0 = time.monotonic()
    try:
        s = evaluate(
            weights=str(WEIGHTS), ray=True, binary=str(BIN), serve_args=["--max-batch", "1"], server_host="127.0.0.1",
            env_factory=functools.partial(make_standin_env, hang_s=3 * RAY_CHAIN_TIMEOUT_S, hang_marker=str(marker)),
            harness_factory=StandInHarness, sequences=[hang, *seqs], ep_len=EP_LEN, workers=2,
            out=tmp_path / "ray_gpu.jsonl", progress=False, chain_timeout_s=RAY_CHAIN_TIMEOUT_S,
        )  # fmt: skip
    finally:
        done.set()
        watcher.join()
    walls = [round(r["timing"]["wall_s"], 1) for r in s.results[1:]]
    print(f"\nper-GPU evaluation: {time.monotonic() - t0:.1f} s in all; the other chains' wall times {walls} s")
    assert free_gpus and min(free_gpus) == 0.0, f"no actor held the GPU: free GPUs seen {sorted(set(free_gpus))}"
    assert s.ran == CHAINS + 1
    (err,) = s.errors
    assert err["chain"] == 0 and "timed out: ray worker" in err["error"] and "chain_timeout_s" in err["error"], err
    assert marker.exists(), "the environment never hung"
    # Chains 1.. are the reference's 0..: the same sequences, subtasks, successes and steps.
    assert [chain_outcome(r)[1:] for r in s.results[1:]] == [chain_outcome(r)[1:] for r in ref.results]
    assert all(r["timing"]["server_s"] > 0 for r in s.results[1:])
    hung_pid = int(marker.read_text())
    deadline = time.monotonic() + 30
    while (_alive(hung_pid) or _serve_processes() - before) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not _alive(hung_pid), "the hung worker actor's process is still running"
    assert not _serve_processes() - before, "the policy-server actor's robouniview serve is still running"
