"""``dlirl.procs.die_with_parent``: a pool worker ends when its parent is killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

PARENT = """
import os, sys, time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import dlirl.procs
from dlirl.procs import die_with_parent


def watchdog_only(parent_pid):
    dlirl.procs.PR_SET_PDEATHSIG = 0  # not a prctl option: the call fails, the thread is left
    die_with_parent(parent_pid)


if __name__ == "__main__":
    init = {"on": die_with_parent, "watchdog": watchdog_only}.get(sys.argv[1])
    pool = ProcessPoolExecutor(1, mp_context=get_context("spawn"), initializer=init,
                               initargs=(os.getpid(),) if init else ())
    print(pool.submit(os.getpid).result(), flush=True)
    pool.submit(time.sleep, 60)  # the worker is busy, as in the middle of a run
    time.sleep(60)
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")  # a zombie has ended; only its exit status is left


def _start(tmp_path: Path, mode: str) -> tuple[subprocess.Popen[str], int]:
    (tmp_path / "parent.py").write_text(PARENT)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    parent = subprocess.Popen([sys.executable, str(tmp_path / "parent.py"), mode],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                              env=env)  # stderr: the killed pool's semaphore warnings
    assert parent.stdout is not None
    worker = int(parent.stdout.readline())
    assert _alive(worker)
    return parent, worker


def _gone_within(pid: int, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if not _alive(pid):
            return True
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("mode", ["on", "watchdog"])
def test_a_worker_dies_with_its_killed_parent(mode: str, tmp_path: Path) -> None:
    parent, worker = _start(tmp_path, mode)
    parent.send_signal(signal.SIGKILL)
    parent.wait(10)
    assert _gone_within(worker, 5.0)


def test_without_it_the_worker_outlives_its_parent(tmp_path: Path) -> None:
    """The case the initializer is for (so the test above can fail)."""
    parent, worker = _start(tmp_path, "off")
    parent.send_signal(signal.SIGKILL)
    parent.wait(10)
    try:
        assert not _gone_within(worker, 1.0)
    finally:
        os.kill(worker, signal.SIGKILL)
