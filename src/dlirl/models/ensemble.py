"""The ensemble model kind: K models of one kind trained with seeds S..S+K-1, saved as one
model folder and driven as one policy (docs/models.md, "Ensembles of seeds").

An ensemble folder holds model.json (the format's header with kind "ensemble", the members'
kind, their folders and seeds, the shared schema, provenance) and one ordinary model folder
per member, ``members/0``, ``members/1``, ... It is written atomically as one folder, like
every model. ``policy()`` is dlirl.models.policy.EnsemblePolicy of the members' policies;
members that draw their lane changes (``lane_change_scale``) act on their expected ay inside
the ensemble, which is wrapped in one hazard decision (dlirl.models.lane_hazard).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dlirl.errors import ConfigError, ModelFileError, short_repr
from dlirl.features.schema import FeatureSchema
from dlirl.io import atomic_dir, write_json
from dlirl.models import limits
from dlirl.models.format import META, header, model_schema
from dlirl.models.policy import EnsemblePolicy, Policy

KIND = "ensemble"
#: The kinds an ensemble's members may be (all of one kind).
MEMBER_KINDS = ("dlirl", "localized")
#: Most members an ensemble file may name.
MAX_MEMBERS = limits.MAX_MEMBERS
#: The keys of an ensemble's model.json besides the format's header, the schema and provenance.
ENSEMBLE_KEYS = ("member_kind", "members", "seeds")


def member_folder(k: int) -> str:
    """The folder of member ``k`` inside an ensemble folder."""
    return f"members/{k}"


class EnsembleModel:
    """K trained models of one kind (``members``, sharing ``schema``) acting as one policy.

    ``seeds`` are the members' training seeds (default: each member's ``meta["seed"]``);
    ``meta`` the ensemble's provenance, written to model.json beside the members' own
    (default: ``shared_meta``, what every member's says alike)."""

    kind = KIND

    def __init__(self, members: Sequence[Any], seeds: Sequence[int | None] | None = None,
                 meta: dict[str, Any] | None = None) -> None:
        self.members = tuple(members)
        if not self.members:
            raise ConfigError("an ensemble needs at least one member model")
        if len(self.members) > MAX_MEMBERS:
            raise ConfigError(f"an ensemble has at most {MAX_MEMBERS} members, got "
                              f"{len(self.members)}")
        kinds = [getattr(m, "kind", None) for m in self.members]
        if kinds[0] not in MEMBER_KINDS or len(set(kinds)) != 1:
            raise ConfigError(f"ensemble members must all be of one kind of {list(MEMBER_KINDS)}, "
                              f"got {kinds}")
        self.member_kind: str = kinds[0]
        self.schema: FeatureSchema = self.members[0].schema
        for k, m in enumerate(self.members[1:], start=1):
            m.schema.check_compatible(self.schema, what=f"ensemble's member 0 (member {k})")
        self.seeds = (tuple(m.meta.get("seed") for m in self.members) if seeds is None
                      else tuple(seeds))
        if len(self.seeds) != len(self.members):
            raise ConfigError(f"{len(self.seeds)} seeds for {len(self.members)} ensemble members")
        self.meta: dict[str, Any] = shared_meta(self.members) if meta is None else dict(meta)
        hazard_scales(self.members)  # mixed hazard and expected lane changes: refused now

    def __len__(self) -> int:
        return len(self.members)

    def policy(self) -> Policy:
        """EnsemblePolicy of the members' policies; members with the lane-change hazard act on
        their expected ay inside it, and the ensemble draws the starts from the mean π with the
        geometric mean of their scales c (HazardLaneChanges)."""
        policies = [m.policy() for m in self.members]
        scales = hazard_scales(self.members)
        if scales is None:
            return EnsemblePolicy(policies)
        from dlirl.models.lane_hazard import HazardLaneChanges

        for p in policies:  # the expected ay: the one hazard decision is the ensemble's
            p.lane_change_scale = None
        return HazardLaneChanges(EnsemblePolicy(policies), scale=geometric_mean(scales))

    def save(self, path: str | Path) -> Path:
        """Write the ensemble folder (model.json + members/k) atomically; returns the path."""
        path = Path(path)
        meta = {**header(KIND), "member_kind": self.member_kind,
                "members": [member_folder(k) for k in range(len(self.members))],
                "seeds": list(self.seeds), "schema": self.schema.to_json(), **self.meta}
        with atomic_dir(path) as tmp:
            for k, m in enumerate(self.members):
                m.save(tmp / member_folder(k))
            write_json(tmp / META, meta)
        return path

    @classmethod
    def load(cls, path: Path, meta: dict[str, Any]) -> EnsembleModel:
        """The ensemble in the folder ``path`` (dlirl.models.checkpoint's registry): its
        model.json checked (ModelFileError naming it and the key), then every member loaded
        and verified as a model of the member kind and of the ensemble's schema (a missing or
        corrupt member: ModelFileError naming its file; another schema: SchemaError)."""
        from dlirl.models.checkpoint import load_model

        where = path / META
        try:
            kind = limits.choice(meta.get("member_kind"), "member_kind", MEMBER_KINDS)
            folders = meta.get("members")
            if not isinstance(folders, list) or not 1 <= len(folders) <= MAX_MEMBERS:
                raise ConfigError(f"members must be a list of 1 to {MAX_MEMBERS} member folders, "
                                  f"got {short_repr(folders, 60)}")
            for k, f in enumerate(folders):
                if f != member_folder(k):
                    raise ConfigError(f"members[{k}] must be {member_folder(k)!r}, got "
                                      f"{short_repr(f, 60)}")
            seeds = meta.get("seeds")
            if not isinstance(seeds, list) or len(seeds) != len(folders):
                raise ConfigError(f"seeds must be a list of {len(folders)} seeds, got "
                                  f"{short_repr(seeds, 60)}")
            for k, s in enumerate(seeds):
                if s is not None:
                    limits.integer(s, f"seeds[{k}]", 0, 2**32 - 1)
        except ConfigError as exc:
            raise ModelFileError(f"{where}: {exc}") from None
        schema = model_schema(meta, path)
        members = [load_model(path / f, schema=schema, kind=kind) for f in folders]
        try:
            return cls(members, seeds, provenance(meta))
        except ConfigError as exc:
            raise ModelFileError(f"{where}: {exc}") from None


def provenance(meta: dict[str, Any]) -> dict[str, Any]:
    """The keys of an ensemble's model.json that are its provenance (role, culture, ...)."""
    from dlirl.models.format import FORMAT_KEYS

    return {k: v for k, v in meta.items() if k not in FORMAT_KEYS and k not in ENSEMBLE_KEYS}


#: The provenance keys an ensemble takes from its members where all of them agree.
SHARED_META = ("role", "culture", "fraction", "mode", "seed")


def shared_meta(members: Sequence[Any]) -> dict[str, Any]:
    """The SHARED_META keys on which every member's ``meta`` agrees (role, culture, fraction;
    of recalibrated members also their mode and seed)."""
    metas = [getattr(m, "meta", {}) for m in members]
    return {k: metas[0][k] for k in SHARED_META
            if k in metas[0] and all(k in d and d[k] == metas[0][k] for d in metas)}


def hazard_scales(members: Sequence[Any]) -> list[float] | None:
    """The members' lane-change hazard scales c, or None where no member has one; members
    of which only some have one are a ConfigError (an ensemble decides its lane changes one
    way)."""
    scales = [getattr(getattr(m, "config", None), "lane_change_scale", None) for m in members]
    if all(c is None for c in scales):
        return None
    if any(c is None for c in scales):
        drawn = [k for k, c in enumerate(scales) if c is not None]
        raise ConfigError(f"ensemble members {drawn} draw their lane changes (lane_change_scale) "
                          "and the others do not: train every member with the same lane changes")
    return [float(c) for c in scales if c is not None]


def geometric_mean(values: Sequence[float]) -> float:
    """exp(mean(log v)): the mean of the hazard scales c, which divide the start's odds
    (dlirl.models.lane_hazard: q'/(1-q') = q/(1-q) / c), so that log c shifts its log-odds."""
    return math.exp(sum(math.log(v) for v in values) / len(values))
