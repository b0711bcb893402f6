"""The scheme registry: every way an experiment deploys a policy on a target, in one place.

Each ``Scheme`` says how it is labelled, which runs it plans from the config (per target and
seed, before the agents setting multiplies them), and how its policy is fitted from the run's
target data (or built without any). ``plan_runs`` and ``execute_run`` of
dlirl.experiments.runner read only this registry; metrics.json and the report take the labels
from the results. See docs/experiments.md ("What runs").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from dlirl.experiments.config import ExperimentConfig
    from dlirl.experiments.runner import CultureData, RunSpec
    from dlirl.features.samples import Samples
    from dlirl.models.idm import IDMPolicy


@dataclass
class FitInput:
    """What a scheme's ``fit`` gets: the run, its target's data, the training vehicles chosen
    for the run's amount (None for schemes without target data), the experiment's train
    settings and archetype folders."""

    spec: RunSpec
    data: CultureData
    train: Samples | None
    keys: list[str]
    settings: dict[str, Any]
    archetypes: dict[str, str]


@dataclass
class Fitted:
    """A fitted scheme: a new model to save beside the run, an existing model folder, or a
    policy that needs no model (the references)."""

    model: Any = None
    model_dir: Path | None = None
    policy: Any = None


#: (fraction, vehicles) amounts of target data
Amounts = list[tuple[float | None, int | None]]


@dataclass(frozen=True)
class Scheme:
    """One deployment scheme.

    ``name`` is RunSpec.scheme; ``label(spec)`` the label of its runs (before the agents
    suffix); ``plan(cfg, target, seed)`` its runs' (cumulants, mode, fraction, vehicles); it
    uses target data iff ``uses_data``; ``fit`` builds its policy; ``dlirl`` schemes record
    their culture vector; ``reference`` schemes (replay, constant velocity) drive every
    target as they are: no longitudinal-only wrapper, no one-step error for replay.
    """

    name: str
    label: Callable[[RunSpec], str]
    plan: Callable[[ExperimentConfig, int], list[tuple[str | None, str | None, float | None,
                                                       int | None]]]
    fit: Callable[[FitInput], Fitted]
    uses_data: bool = True
    dlirl: bool = False
    reference: bool = False
    one_step: bool = True


def _first_seed(cfg: ExperimentConfig, seed: int) -> bool:
    """Schemes without target data and without randomness run once per target."""
    return seed == cfg.seeds[0]


def _amounts(fractions: tuple[float, ...], cfg: ExperimentConfig) -> Amounts:
    return [(f, None) for f in fractions] + [(None, n) for n in cfg.schemes.vehicles]


# ---------------------------------------------------------------------------- fitting
def _fit_direct(x: FitInput) -> Fitted:
    assert x.spec.cumulants is not None
    return Fitted(model_dir=Path(x.archetypes[x.spec.cumulants]))


def _fit_recalibrated(x: FitInput) -> Fitted:
    from dlirl.models.checkpoint import load_model
    from dlirl.train import recalibrate

    spec = x.spec
    assert spec.cumulants is not None and spec.mode is not None and x.train is not None
    archetype = load_model(Path(x.archetypes[spec.cumulants]), kind="dlirl")
    return Fitted(model=recalibrate(archetype, x.train, seed=spec.seed, mode=spec.mode,
                                    prior=x.settings["recalibration_prior"],
                                    culture=spec.target, fraction=spec.fraction,
                                    device=x.settings.get("device", "cpu")))


def trainer_options(settings: dict[str, Any], dataset_path: str | Path | None, val: Samples,
                    *, longitudinal_only: bool, seed: int) -> dict[str, Any]:
    """The ``selection`` and ``recovery`` keywords of train_archetype and train_localized for a
    culture (``settings``: the ``[train]`` table): closed-loop selection drives ``val``'s
    vehicles in the culture's dataset (a seeded choice of them; with fewer than two the
    trainer runs its epochs without early stopping, docs/models.md), recovery gets the dataset
    to drive in. Keywords at their defaults are left out. ``dataset_path`` None: no dataset
    (a features folder), which closed-loop selection cannot do without."""
    from dlirl.data.dataset import Dataset
    from dlirl.errors import ConfigError

    out: dict[str, Any] = {}
    closed_loop = settings["selection"] == "closed-loop"
    if closed_loop and dataset_path is None:
        raise ConfigError("selection closed-loop drives the validation vehicles in their "
                          "dataset: give a canonical dataset, not a features folder")
    needs = closed_loop or settings["recovery"] != "none"
    dataset = Dataset.open(dataset_path) if needs and dataset_path is not None else None
    if closed_loop:
        from dlirl.train.selection import ClosedLoopValidator

        assert dataset is not None
        out["validate"] = ClosedLoopValidator(dataset, val.vehicle_keys(), seed=seed,
                                              longitudinal_only=longitudinal_only,
                                              schema=val.schema)
    if settings["recovery"] != "none":
        out.update(recovery=settings["recovery"], dataset=dataset)
    return out


def _fit_localized(x: FitInput) -> Fitted:
    """The LSTM trained on the run's target vehicles, choosing its epoch on the same share of
    the target's validation vehicles; with ``[train] localized_ensemble`` K > 1 a seed
    ensemble of K such LSTMs on the same vehicles (seeds S..S+K-1, S the run's seed: member S
    is the single LSTM of the run)."""
    from dlirl.train import train_localized
    from dlirl.train.ensemble import train_ensemble

    assert x.train is not None
    train = x.train
    share = len(x.keys) / len(x.data.train_keys())
    val = x.data.val_share(share, x.spec.seed)

    def member(seed: int) -> Any:
        return train_localized(
            train, val, epochs=int(x.settings["localized_epochs"]),
            batch_size=int(x.settings["batch_size"]), seed=seed, progress=False,
            device=x.settings.get("device", "cpu"),
            **trainer_options(x.settings, x.data.dataset_path, val,
                              longitudinal_only=x.data.longitudinal_only, seed=seed))

    k = int(x.settings.get("localized_ensemble", 1))
    return Fitted(model=member(x.spec.seed) if k == 1 else train_ensemble(member, k, x.spec.seed))


def scheme_idm(train: Samples, *, lateral: bool) -> IDMPolicy:
    """The ``idm`` scheme's model: calibrated on spacing in closed loop, as traffic engineers
    calibrate IDM (started from the one-step fit, the better of the two kept); the one-step fit
    where the training vehicles hold no car-following episode."""
    from dlirl.errors import DataFormatError
    from dlirl.models.idm import calibrate_idm

    try:
        return calibrate_idm(train, lateral=lateral, method="spacing")
    except DataFormatError:  # no leader followed long enough: nothing to calibrate on spacing
        return calibrate_idm(train, lateral=lateral)


def _fit_idm(x: FitInput) -> Fitted:
    assert x.train is not None
    return Fitted(model=scheme_idm(x.train, lateral=not x.data.longitudinal_only))


def _fit_reference(name: str) -> Callable[[FitInput], Fitted]:
    def fit(x: FitInput) -> Fitted:
        from dlirl.sim import reference_policy

        return Fitted(policy=reference_policy(name))
    return fit


# --------------------------------------------------------------------------- planning
def _plan_replay(cfg: ExperimentConfig, seed: int) -> list[Any]:
    return [(None, None, None, None)] if cfg.schemes.replay and _first_seed(cfg, seed) else []


def _plan_constant_velocity(cfg: ExperimentConfig, seed: int) -> list[Any]:
    ok = cfg.schemes.constant_velocity and _first_seed(cfg, seed)
    return [(None, None, None, None)] if ok else []


def _plan_direct(cfg: ExperimentConfig, seed: int) -> list[Any]:
    if not (cfg.schemes.direct and _first_seed(cfg, seed)):
        return []
    return [(c, None, None, None) for c in cfg.schemes.cumulants]


def _plan_cross(cfg: ExperimentConfig, seed: int) -> list[Any]:
    s = cfg.schemes
    return [(c, "w", f, n) for c in s.cumulants for f, n in _amounts(s.cross_fractions, cfg)]


def _plan_ablation(cfg: ExperimentConfig, seed: int) -> list[Any]:
    s = cfg.schemes
    if not (s.ablations and s.cumulants):
        return []
    return [(s.cumulants[0], m, f, None) for m in s.ablations for f in s.cross_fractions]


def _plan_localized(cfg: ExperimentConfig, seed: int) -> list[Any]:
    return [(None, None, f, n) for f, n in _amounts(cfg.schemes.localized_fractions, cfg)]


def _plan_idm(cfg: ExperimentConfig, seed: int) -> list[Any]:
    return [(None, None, f, n) for f, n in _amounts(cfg.schemes.idm_fractions, cfg)]


#: Every scheme, in the order runs are planned and reported.
SCHEMES: dict[str, Scheme] = {s.name: s for s in (
    Scheme("replay", lambda r: "replay", _plan_replay, _fit_reference("replay"),
           uses_data=False, reference=True, one_step=False),
    Scheme("constant-velocity", lambda r: "constant velocity", _plan_constant_velocity,
           _fit_reference("constant-velocity"), uses_data=False, reference=True),
    Scheme("direct", lambda r: f"direct ({r.cumulants})", _plan_direct, _fit_direct,
           uses_data=False, dlirl=True),
    Scheme("cross", lambda r: f"cross-cultural ({r.cumulants})", _plan_cross,
           _fit_recalibrated, dlirl=True),
    Scheme("ablation", lambda r: f"ablation {r.mode} ({r.cumulants})", _plan_ablation,
           _fit_recalibrated, dlirl=True),
    Scheme("localized", lambda r: "localized LSTM", _plan_localized, _fit_localized),
    Scheme("idm", lambda r: "calibrated IDM", _plan_idm, _fit_idm),
)}

#: Label suffix of the runs whose other vehicles are reactive (sim.agents = "idm").
AGENTS_SUFFIX: dict[str, str] = {"log": "", "idm": " | idm agents"}


def scheme(name: str) -> Scheme:
    """The registered scheme ``name``, or a ConfigError listing the known ones."""
    from dlirl.errors import ConfigError

    if name not in SCHEMES:
        raise ConfigError(f"unknown scheme {name!r} (known: {', '.join(SCHEMES)})")
    return SCHEMES[name]
