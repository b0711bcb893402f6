"""``--backend ray --address ADDR`` against a real Ray cluster: a head started with
``ray start --head`` on the loopback address and one worker node joined with
``ray start --address``, as a user starts them (docs/experiments.md, "A Ray cluster"). The
runs on the cluster give the local pool's metrics, a finished run is never redone, and a run
whose worker process dies runs again. The cluster is stopped by its process groups (never
``ray stop``, which would stop every Ray of the machine), also when the test fails."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from dlirl.experiments import runner
from dlirl.experiments.config import parse_config

pytestmark = pytest.mark.slow

TINY = {
    "name": "cluster", "seeds": [0],
    "source": {"preset": "germany", "minutes": 1},
    "targets": [{"preset": "china", "minutes": 1}],
    "schemes": {"cross_cultural": [0.5], "cumulants": ["learned"], "localized": [1.0],
                "idm": [], "ablations": []},
    "train": {"archetype_epochs": 1, "localized_epochs": 1},
    "sim": {"egos": 2}, "metrics": {"realism_rollouts": 0, "bootstrap": 100},
}
#: Ray's smallest object store (bytes): the runs pass only paths and small dicts.
OBJECT_STORE = 80 * 1024 * 1024
RAY = str(Path(sys.executable).with_name("ray"))


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """End the process group of one ``ray start --block`` (its GCS, raylet, agents)."""
    for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                proc.wait()
                return
            proc.poll()
            time.sleep(0.2)


def _start(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as fh:
        return subprocess.Popen([RAY, "start", "--block", "--disable-usage-stats",
                                 "--node-ip-address", "127.0.0.1", "--num-cpus", "1",
                                 "--object-store-memory", str(OBJECT_STORE), *args],
                                env=env, stdout=fh, stderr=subprocess.STDOUT,
                                start_new_session=True)


def _wait_for_nodes(address: str, n: int, procs: list[subprocess.Popen[bytes]],
                    logs: list[Path], timeout: float = 90.0) -> None:
    import ray

    deadline = time.monotonic() + timeout
    while True:
        for p, log in zip(procs, logs, strict=True):
            if p.poll() is not None:
                raise AssertionError(f"ray start exited {p.returncode}:\n{log.read_text()[-2000:]}")
        try:
            if not ray.is_initialized():
                ray.init(address=address, log_to_driver=False)
            if sum(1 for node in ray.nodes() if node["Alive"]) >= n:
                return
        except (ConnectionError, RuntimeError):
            pass
        if time.monotonic() > deadline:
            raise AssertionError(f"no {n} Ray nodes after {timeout} s:\n"
                                 + "\n".join(log.read_text()[-1500:] for log in logs))
        time.sleep(0.5)


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[str]:
    """A head and one worker node on 127.0.0.1; yields the head's address."""
    import ray

    ray.shutdown()  # an earlier test's local Ray would stand in for the cluster
    # The installed Ray refuses `ray start --head` without a cluster token (made by
    # `ray get-auth-token --generate`); every node and the driver get it from RAY_AUTH_TOKEN
    # (set for the session in conftest.py: Ray reads it once per process), so nothing is
    # written under ~/.ray.
    token = os.environ["RAY_AUTH_TOKEN"]
    env = {**os.environ, "RAY_AUTH_TOKEN": token, "RAY_USAGE_STATS_ENABLED": "0",
           "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    gcs, client, agent_head, agent_worker = _free_ports(4)
    address = f"127.0.0.1:{gcs}"
    temp = Path("/tmp") / f"dlirl-ray-{os.getpid()}"  # short: Ray's socket paths are limited
    logs = [tmp_path / "head.log", tmp_path / "worker.log"]
    procs = [_start(["--head", "--port", str(gcs), "--include-dashboard", "false",
                     "--ray-client-server-port", str(client),
                     "--dashboard-agent-listen-port", str(agent_head), "--temp-dir", str(temp)],
                    env, logs[0])]
    try:
        time.sleep(3)
        procs.append(_start(["--address", address,
                             "--dashboard-agent-listen-port", str(agent_worker)], env, logs[1]))
        _wait_for_nodes(address, 2, procs, logs)
        yield address
    finally:
        ray.shutdown()
        for p in reversed(procs):
            _stop(p)
        shutil.rmtree(temp, ignore_errors=True)


def _metrics(out: Path) -> dict[str, Any]:
    doc = json.loads((out / "metrics.json").read_text())
    return {r["key"]: r["metrics"] for r in doc["runs"]}


def test_cluster_gives_the_local_results_and_never_redoes_a_run(
        cluster: str, tmp_path: Path) -> None:
    import ray

    cfg = parse_config(TINY)
    local = tmp_path / "local"
    runner.run_experiment(cfg, local, workers=1, progress=False)
    out = tmp_path / "cluster"
    shutil.copytree(local / "cache", out / "cache")  # the same cultures and archetype
    runner.run_experiment(cfg, out, backend="ray", address=cluster, progress=False)
    assert _metrics(out) == _metrics(local)
    results = sorted((out / "runs").glob("*/result.json"))
    assert len(results) == len(runner.plan_runs(cfg)) == 5
    # the runs were spread over both nodes (OUT/timing.json: run key -> Ray node)
    nodes = json.loads((out / "timing.json").read_text())["nodes"]
    assert set(nodes) == {r.parent.name for r in results} and len(set(nodes.values())) == 2
    # finished runs are not redone: only the one whose folder is removed runs again
    stamps = {r: r.stat().st_mtime_ns for r in results}
    shutil.rmtree(results[0].parent)
    runner.run_experiment(cfg, out, backend="ray", address=cluster, progress=False)
    assert results[0].is_file()
    assert {r: r.stat().st_mtime_ns for r in results[1:]} == {
        r: stamps[r] for r in results[1:]}
    assert _metrics(out) == _metrics(local)
    assert ray.is_initialized()


def test_a_run_whose_worker_dies_on_the_cluster_runs_again(cluster: str, tmp_path: Path) -> None:
    """A worker process that dies mid-run (os._exit, runkit.py) is replaced and the run sent
    again (runner.RUN_RETRIES); the runs that had finished are never run again."""
    import runkit  # tests/experiments: on the nodes' PYTHONPATH too

    ctx = runkit.context(tmp_path)
    ctx.sim.update(die_seed=1, wait_for=[0])
    specs = runkit.specs(3)
    runkit.execute(specs[2], ctx)  # finished before
    (tmp_path / "executed.log").unlink()
    results = runner.run_all(specs, ctx, backend="ray", address=cluster, progress=False,
                             execute=runkit.execute)
    assert [r.metrics["ade"] for r in results] == [0.0, 1.0, 2.0]
    assert runkit.executed(tmp_path) == [0, 1, 1]
    assert (tmp_path / "died-1").read_text() == "1"


def test_head_refuses_to_start_without_a_token(tmp_path: Path) -> None:
    """What docs/experiments.md tells a new user: the installed Ray wants a cluster token."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
    env.update(HOME=str(tmp_path), RAY_USAGE_STATS_ENABLED="0")  # no ~/.ray/auth_token
    (port,) = _free_ports(1)
    out = subprocess.run([RAY, "start", "--head", "--node-ip-address", "127.0.0.1", "--port",
                          str(port), "--num-cpus", "1", "--include-dashboard", "false",
                          "--temp-dir", str(Path("/tmp") / f"dlirl-ray-{os.getpid()}-t")],
                         env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode != 0
    assert "ray get-auth-token --generate" in out.stdout + out.stderr
