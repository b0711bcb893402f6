"""Worker processes that die with their parent (a killed ``dlirl experiment`` leaves none)."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time

#: prctl option: the signal the kernel sends this process when its parent ends (linux/prctl.h).
PR_SET_PDEATHSIG = 1
#: Seconds between the watchdog's looks at the parent.
WATCH_EVERY_S = 0.5


def die_with_parent(parent_pid: int) -> None:
    """Process-pool initializer: end this process as soon as ``parent_pid`` is gone.

    On Linux the kernel sends SIGKILL when the parent dies (``prctl(PR_SET_PDEATHSIG)``);
    everywhere, a daemon thread also checks the parent's pid, as the fallback. Pass the
    parent's ``os.getpid()``: if it is gone already, this process ends at once."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)
    threading.Thread(target=_watch, args=(parent_pid,), daemon=True,
                     name="dlirl-parent-watchdog").start()


def _watch(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(WATCH_EVERY_S)
    os.kill(os.getpid(), signal.SIGKILL)  # not sys.exit: the main thread may be mid-task
