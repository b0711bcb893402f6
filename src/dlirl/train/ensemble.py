"""Training and recalibrating seed ensembles (dlirl.models.ensemble; docs/models.md, "Ensembles
of seeds").

``train_ensemble`` trains K members with seeds S, S+1, ..., S+K-1 through any single-model
trainer, each exactly as that trainer trains one model of its seed (choosing its own epoch).
With a ``partial`` folder, every finished member is saved there at once, and a later call with
the same ``identity`` loads those instead of training them again: an interruption loses only
the member in progress.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dlirl.errors import ConfigError
from dlirl.features.samples import Samples
from dlirl.io import write_json
from dlirl.models.ensemble import MAX_MEMBERS, EnsembleModel

#: The marker of a partial ensemble folder (its finished members and the run's identity).
PARTIAL = "partial.json"
PARTIAL_FORMAT = "dlirl-ensemble-partial"
MAX_SEED = 2**32 - 1


def member_seeds(k: int, seed: int) -> list[int]:
    """The seeds S, S+1, ..., S+K-1 of K members (ConfigError outside 1..MAX_MEMBERS members
    or past the largest seed)."""
    if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= MAX_MEMBERS:
        raise ConfigError(f"an ensemble has 1 to {MAX_MEMBERS} members, got {k!r}")
    if not 0 <= seed or seed + k - 1 > MAX_SEED:
        raise ConfigError(f"seeds {seed}..{seed + k - 1} of {k} members: a seed must be in "
                          f"[0, {MAX_SEED}]")
    return list(range(seed, seed + k))


def partial_folder(output: str | Path) -> Path:
    """Where the finished members of an ensemble bound for ``output`` wait: OUTPUT.partial."""
    return Path(f"{output}.partial")


def _open_partial(folder: Path, identity: dict[str, Any], restart: bool) -> None:
    """Make ``folder`` the partial folder of the run ``identity``: create it, keep it where it
    is of this run, start it over where ``restart`` and it is of another (ConfigError naming
    the first differing setting otherwise). A folder that is no partial ensemble is never
    deleted: the user did not name it (ConfigError)."""
    marker = folder / PARTIAL
    if marker.is_file():
        try:
            there = json.loads(marker.read_text())
        except (OSError, ValueError):
            there = {}
        old = there.get("identity") if isinstance(there, dict) else None
        if old == identity:
            return
        if not restart:
            keys = sorted(set(identity) | set(old or {}))
            key = next((k for k in keys if (old or {}).get(k) != identity.get(k)), "format")
            raise ConfigError(f"{folder}: holds the finished members of another run ({key}: "
                              f"{(old or {}).get(key)!r} there, {identity.get(key)!r} now); "
                              "remove it, or add --force to start over")
        shutil.rmtree(folder)
    elif folder.exists() and any(folder.iterdir()):  # not ours: never deleted, even restarted
        raise ConfigError(f"{folder}: a folder that is not a partial ensemble; name another "
                          "output or remove it")
    folder.mkdir(parents=True, exist_ok=True)
    write_json(marker, {"format": PARTIAL_FORMAT, "identity": identity})


def train_ensemble(
    train_member: Callable[[int], Any],
    k: int,
    seed: int = 0,
    *,
    partial: str | Path | None = None,
    identity: dict[str, Any] | None = None,
    restart: bool = False,
    meta: dict[str, Any] | None = None,
    progress: bool = False,
    log: list[dict[str, Any]] | None = None,
) -> EnsembleModel:
    """An EnsembleModel of ``k`` members, member i = ``train_member(seed + i)`` (a model of
    kind dlirl or localized, e.g. ``lambda s: train_archetype(train, val, seed=s, ...)``).

    ``partial`` (a folder): each finished member is saved there as ``seed-<s>``, and members
    already there from an earlier call with the same ``identity`` (a JSON object naming the
    run: data, settings) are loaded, not trained; an earlier run of another identity is a
    ConfigError, or with ``restart`` discarded. The folder stays until the caller has saved
    the ensemble and calls ``finish_partial``. ``meta``: the ensemble's provenance (default:
    what its members share, EnsembleModel).
    ``progress``: one line per member on stderr. ``log``: where given, one entry per member
    (seed, reused, seconds, cpu_seconds) is appended to it.
    """
    from dlirl.models.checkpoint import load_model

    seeds = member_seeds(k, seed)
    folder = None if partial is None else Path(partial)
    if folder is not None:
        _open_partial(folder, identity or {}, restart)
    members = []
    for i, s in enumerate(seeds):
        t0, c0 = time.perf_counter(), time.process_time()
        done = None if folder is None else folder / f"seed-{s}"
        reused = done is not None and (done / "model.json").is_file()
        if done is not None and reused:
            model = load_model(done)
        else:
            model = train_member(s)
            if done is not None:
                model.save(done)
        members.append(model)
        row = {"seed": s, "reused": reused, "seconds": round(time.perf_counter() - t0, 2),
               "cpu_seconds": round(time.process_time() - c0, 2)}
        if log is not None:
            log.append(row)
        if progress:
            print(f"ensemble member {i + 1}/{k} (seed {s}): "
                  f"{'reused from ' + str(folder) if reused else 'trained'} "
                  f"in {row['seconds']:.1f} s", file=sys.stderr)
    return EnsembleModel(members, seeds, meta)


def finish_partial(partial: str | Path) -> None:
    """Remove the partial folder of a run whose ensemble is saved (its members are inside)."""
    folder = Path(partial)
    if (folder / PARTIAL).is_file():
        shutil.rmtree(folder)


def recalibrate_ensemble(ensemble: EnsembleModel, target_train: Samples, *,
                         recalibrate_member: Callable[[Any], Any] | None = None,
                         **options: Any) -> EnsembleModel:
    """Every member's culture vector w refitted on the same ``target_train`` samples
    (dlirl.train.dlirl.recalibrate with ``options``: seed, mode, prior, culture, fraction,
    ...; or ``recalibrate_member(member)``, e.g. with the closed-loop fit after it); a new
    EnsembleModel of the recalibrated members with the same seeds."""
    from dlirl.train.dlirl import recalibrate

    check_recalibratable(ensemble)
    fit = recalibrate_member or (lambda m: recalibrate(m, target_train, **options))
    return EnsembleModel([fit(m) for m in ensemble.members], ensemble.seeds)


def check_recalibratable(ensemble: EnsembleModel) -> None:
    """ConfigError unless the members are DLIRL models (the models that have a w)."""
    if ensemble.member_kind != "dlirl":
        raise ConfigError(f"recalibration fits the w of DLIRL models; this ensemble's members "
                          f"are {ensemble.member_kind!r} models")


def checkpoint_seed(checkpoint_dir: str | Path) -> int | None:
    """The seed of the run whose last epoch checkpoint is in ``checkpoint_dir``
    (dlirl.train.loop.fit), None where there is none or it cannot be read: an ensemble's
    members share one checkpoint folder, and only the member of that seed resumes from it."""
    from dlirl.train.loop import LAST

    try:
        info = json.loads((Path(checkpoint_dir) / LAST / "state.json").read_text())
        s = info["identity"]["seed"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return s if isinstance(s, int) and not isinstance(s, bool) else None
