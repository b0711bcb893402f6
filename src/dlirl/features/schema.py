"""The feature schema: which state values a sample holds, shared by features, models and the
simulator. A model saves its schema; loading it against other data checks it (SchemaError)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from dlirl.errors import SchemaError

#: The 8 neighbour directions of the paper, in state order.
DIRECTIONS: tuple[str, ...] = (
    "front",
    "back",
    "left_front",
    "left_alongside",
    "left_back",
    "right_front",
    "right_alongside",
    "right_back",
)

#: The paper's 12 state values i_t, in order.
PAPER_STATE: tuple[str, ...] = ("vx", "vy", "ax_prev", "ay_prev") + tuple(f"ttc_{d}" for d in DIRECTIONS)

#: Extra values closed-loop driving needs (docs/models.md): where the ego is inside its lane.
LANE_STATE: tuple[str, ...] = ("lane_offset", "dist_left_edge", "dist_right_edge")

#: TTC conventions (s): -1 where there is no neighbour; TTC_CAP where one exists but does not close in.
TTC_ABSENT = -1.0
TTC_CAP = 100.0

DECISION_RATE_HZ = 5.0
WINDOW = 4

#: Directions whose gaps are longitudinal (all but the two alongside ones), and the three of
#: them that hold a vehicle the ego follows.
LONGITUDINAL_DIRECTIONS: tuple[str, ...] = tuple(d for d in DIRECTIONS if "alongside" not in d)
LEADER_DIRECTIONS: tuple[str, ...] = tuple(d for d in DIRECTIONS if d.endswith("front"))

#: Neighbour values of the driving schemas (docs/models.md, "State schemas"), per direction d:
#: ``gap_d`` bumper gap (m) clipped to [0, GAP_MAX]; ``rel_speed_d`` closing speed (m/s,
#: positive = approaching); ``vx_d``/``ax_d`` the neighbour's speed (m/s) and previous action
#: (m/s²); ``headway_d`` gap / ego speed (s) up to HEADWAY_MAX; ``d_valid`` 1 where the
#: neighbour exists, else 0. An absent neighbour reads as one far away that does not close in:
#: gap GAP_MAX, rel_speed 0, vx_d = the ego's speed, ax_d 0, headway HEADWAY_MAX, valid 0.
NEIGHBOUR_QUANTITIES: tuple[str, ...] = ("gap", "rel_speed", "vx", "ax", "headway")
#: m, centre to centre along x: neighbours farther away are not sensed (features, profiles
#: and the simulator, whose worlds hold the logged vehicles within this range).
SENSING_RANGE = 150.0
#: The largest gap (m) a state holds, and the gap of an absent neighbour: the sensing range.
GAP_MAX = SENSING_RANGE
#: The largest time headway (s) a state holds, and the headway of an absent leader or a
#: stopped ego.
HEADWAY_MAX = 10.0
#: Scale (m) of the bounded gap transform g / (g + GAP_SCALE) that the model's input transform
#: applies (dlirl.models.transform): half-way at 30 m, 0.83 at GAP_MAX.
GAP_SCALE = 30.0


def neighbour_columns(direction: str, quantities: tuple[str, ...] = NEIGHBOUR_QUANTITIES
                      ) -> tuple[str, ...]:
    """State columns of ``quantities`` of the neighbour in ``direction``, then its valid flag."""
    return tuple(f"{q}_{direction}" for q in quantities) + (f"{direction}_valid",)


#: Every column ``compute_state`` can build.
KNOWN_COLUMNS: frozenset[str] = frozenset(
    PAPER_STATE + LANE_STATE + tuple(c for d in DIRECTIONS for c in neighbour_columns(d)))

#: The named schemas (``FeatureSchema.named``): ``paper`` the paper's 12 values plus the lane
#: state (the default); ``driving`` that plus, per longitudinal direction, gap, relative speed
#: and valid flag, and for the three leaders also their speed, acceleration and headway;
#: ``car-following`` the ego's speed and previous longitudinal action and its leader's values,
#: for data without lateral motion (a model trained on it can drive on any road).
SCHEMA_COLUMNS: dict[str, tuple[str, ...]] = {
    "paper": PAPER_STATE + LANE_STATE,
    "driving": PAPER_STATE + LANE_STATE + tuple(
        c for d in LONGITUDINAL_DIRECTIONS
        for c in neighbour_columns(d, NEIGHBOUR_QUANTITIES if d in LEADER_DIRECTIONS
                                   else ("gap", "rel_speed"))),
    "car-following": ("vx", "ax_prev") + neighbour_columns("front"),
}
SCHEMA_NAMES: tuple[str, ...] = tuple(SCHEMA_COLUMNS)

#: The previous action in the state: the columns ``drop_prev_action`` removes and
#: ``ax_prev_dropout`` blanks (dlirl.train).
PREV_ACTION_COLUMNS: tuple[str, ...] = ("ax_prev", "ay_prev")


@dataclass(frozen=True)
class FeatureSchema:
    """State columns, decision rate and window length of the samples a model consumes."""

    columns: tuple[str, ...] = PAPER_STATE + LANE_STATE
    decision_rate_hz: float = DECISION_RATE_HZ
    window: int = WINDOW

    @classmethod
    def make(cls, *, lane_state: bool = True, decision_rate_hz: float = DECISION_RATE_HZ,
             window: int = WINDOW) -> FeatureSchema:
        cols = PAPER_STATE + (LANE_STATE if lane_state else ())
        return cls(columns=cols, decision_rate_hz=decision_rate_hz, window=window)

    @classmethod
    def named(cls, name: str, *, decision_rate_hz: float = DECISION_RATE_HZ,
              window: int = WINDOW) -> FeatureSchema:
        """The schema ``name`` of SCHEMA_NAMES; SchemaError naming the choices otherwise."""
        if name not in SCHEMA_COLUMNS:
            raise SchemaError(f"unknown feature schema {name!r} (choose from "
                              f"{', '.join(SCHEMA_NAMES)})")
        return cls(columns=SCHEMA_COLUMNS[name], decision_rate_hz=decision_rate_hz, window=window)

    @property
    def name(self) -> str | None:
        """The name of SCHEMA_NAMES with these columns, or None."""
        return next((n for n, c in SCHEMA_COLUMNS.items() if c == self.columns), None)

    def without(self, *columns: str) -> FeatureSchema:
        """This schema without ``columns`` (those it lacks are ignored)."""
        return replace(self, columns=tuple(c for c in self.columns if c not in columns))

    @property
    def dt(self) -> float:
        return 1.0 / self.decision_rate_hz

    @property
    def n_features(self) -> int:
        return len(self.columns)

    @property
    def lane_state(self) -> bool:
        return all(c in self.columns for c in LANE_STATE)

    def index(self, name: str) -> int:
        return self.columns.index(name)

    def to_json(self) -> dict[str, Any]:
        return {"columns": list(self.columns), "decision_rate_hz": self.decision_rate_hz,
                "window": self.window}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> FeatureSchema:
        return cls(columns=tuple(d["columns"]), decision_rate_hz=float(d["decision_rate_hz"]),
                   window=int(d["window"]))

    def check_compatible(self, other: FeatureSchema, *, what: str = "data") -> None:
        """Raise SchemaError unless ``other`` is the same schema."""
        if self != other:
            diff = []
            if self.columns != other.columns:
                diff.append(f"columns {list(self.columns)} vs {list(other.columns)}")
            if self.decision_rate_hz != other.decision_rate_hz:
                diff.append(f"decision rate {self.decision_rate_hz} vs {other.decision_rate_hz} Hz")
            if self.window != other.window:
                diff.append(f"window {self.window} vs {other.window}")
            raise SchemaError(f"feature schema of the model does not match the {what}: " + "; ".join(diff))
