"""Finding and running the SUMO programs (sumo, netconvert) headless.

Where the binaries are looked for, in order:

1. ``$DLIRL_SUMO_BIN`` if set (a folder; the only place searched then, so a user can pin a
   SUMO build and a test can point it at an empty folder);
2. the ``eclipse-sumo`` package (``import sumo; sumo.SUMO_HOME/bin``), the real binaries: a
   fresh ``pip install eclipse-sumo`` puts them there;
3. the folder of ``sys.executable`` (the virtualenv's ``bin``, where eclipse-sumo also puts
   small Python wrappers) and then ``PATH``.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from dlirl.errors import ExternalToolError

ENV_BIN = "DLIRL_SUMO_BIN"
_STEP = re.compile(rb"Step #(\d+(?:\.\d+)?)")


def _sumo_home() -> Path | None:
    try:
        import sumo  # the eclipse-sumo wheel

        return Path(sumo.SUMO_HOME)
    except ImportError:
        return None


def find_tool(name: str) -> Path:
    """Path of the SUMO program ``name`` (e.g. ``sumo``, ``netconvert``); ExternalToolError
    naming the places searched when it is not found."""
    override = os.environ.get(ENV_BIN)
    if override is not None:
        candidate = Path(override) / name
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return candidate
        raise ExternalToolError(f"SUMO program {name!r} not found in ${ENV_BIN}={override}")
    places: list[Path] = []
    home = _sumo_home()
    if home is not None:
        places.append(home / "bin")
    places.append(Path(sys.executable).parent)
    for folder in places:
        candidate = folder / name
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return candidate
    found = shutil.which(name)
    if found:
        return Path(found)
    raise ExternalToolError(
        f"SUMO program {name!r} not found (searched {', '.join(map(str, places))} and PATH); "
        "install it with 'pip install eclipse-sumo' or set $DLIRL_SUMO_BIN to its folder")


def _env() -> dict[str, str]:
    env = dict(os.environ)
    home = _sumo_home()
    if home is not None:
        env.setdefault("SUMO_HOME", str(home))
    return env


def _error_text(name: str, rc: int, stderr: str) -> str:
    """SUMO's own message on one line: its 'Error:' lines and what follows them."""
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    lines = [ln for ln in lines if not ln.startswith("Warning:")
             and not ln.startswith("Quitting")]
    start = next((i for i, ln in enumerate(lines) if ln.startswith("Error:")), None)
    msg = " ".join(lines[start:] if start is not None else lines[-3:]) or "no message"
    return f"{name} failed (exit code {rc}): {msg}"


def run_tool(name: str, args: Sequence[str], *, cwd: Path,
             on_step: Callable[[float], None] | None = None) -> None:
    """Run a SUMO program in ``cwd``; ExternalToolError carrying its message when it fails.

    ``on_step(t)`` is called with the simulated time parsed from sumo's step log, for progress.
    """
    exe = find_tool(name)
    err_path = cwd / f".{name}.stderr"
    with open(err_path, "wb") as err:
        try:
            proc = subprocess.Popen([str(exe), *args], cwd=cwd, stdout=subprocess.PIPE,
                                    stderr=err, env=_env())
        except OSError as exc:
            raise ExternalToolError(f"cannot start {exe}: {exc.strerror}") from None
        assert proc.stdout is not None
        tail = b""
        while True:
            chunk = os.read(proc.stdout.fileno(), 4096)  # what is there; the step log ends in \r
            if not chunk:
                break
            if on_step is not None:
                tail = (tail + chunk)[-256:]
                steps = _STEP.findall(tail)
                if steps:
                    on_step(float(steps[-1]))
        rc = proc.wait()
    if rc != 0:
        raise ExternalToolError(_error_text(name, rc, err_path.read_text(errors="replace")))
