"""The feature schema: which state values a sample holds, shared by features, models and the
simulator. A model saves its schema; loading it against other data checks it (SchemaError)."""

from __future__ import annotations

from dataclasses import dataclass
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

#: Extra values closed-loop driving needs (DESIGN.md): where the ego is inside its lane.
LANE_STATE: tuple[str, ...] = ("lane_offset", "dist_left_edge", "dist_right_edge")

#: TTC conventions (s): -1 where there is no neighbour; TTC_CAP where one exists but does not close in.
TTC_ABSENT = -1.0
TTC_CAP = 100.0

DECISION_RATE_HZ = 5.0
WINDOW = 4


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
