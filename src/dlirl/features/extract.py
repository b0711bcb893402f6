"""Samples (s, a, s', a') of a canonical dataset at the decision rate.

At decision step t of a track (segment) the sample holds the state window i_{t-3} .. i_t, the
action a_t = (v_{t+1} - v_t) / dt, the next window i_{t-2} .. i_{t+1} and the next action
a_{t+1}; ``has_next`` is False where a_{t+1} does not exist (the next action is then a copy of
a_t, to be masked). The action of step t is never inside s_t: ax_prev at t is a_{t-1}.
States come from ``compute_state`` over every decision frame of a recording at once, one
snapshot per (recording, frame).
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dlirl.cliutil import progress_bar
from dlirl.data.dataset import Dataset
from dlirl.errors import DataFormatError, SchemaError
from dlirl.features.resample import resample
from dlirl.features.samples import Samples
from dlirl.features.schema import FeatureSchema
from dlirl.features.state import compute_state, world_from_rows

if TYPE_CHECKING:  # pandas is imported where a frame is used (dlirl features: during its read)
    import pandas as pd

#: Tracks (segments) with fewer decision steps than this are skipped.
MIN_STEPS = 5


@dataclass
class ExtractReport:
    """What extraction kept and skipped (tracks = vehicles; a segment = a gap-free run)."""

    tracks: int
    tracks_skipped: int  # vehicles without any run of >= min_steps decision steps
    segments_skipped: int  # gap-free runs shorter than min_steps
    decision_frames: int
    samples: int
    min_steps: int

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def __add__(self, other: ExtractReport) -> ExtractReport:
        """The report of two datasets of different recordings (min_steps alike)."""
        return ExtractReport(**{k: v + getattr(other, k) if k != "min_steps" else v
                                for k, v in asdict(self).items()})


def _run_positions(rs: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position of each row within its gap-free run, the run's length and the run id."""
    import pandas as pd

    n = len(rs)
    rec = np.asarray(pd.factorize(rs["recording_id"])[0], dtype=np.int64)
    tid = rs["track_id"].to_numpy(np.int64)
    seg = rs["segment"].to_numpy(np.int64)
    new = np.ones(n, dtype=bool)
    if n > 1:
        new[1:] = (rec[1:] != rec[:-1]) | (tid[1:] != tid[:-1]) | (seg[1:] != seg[:-1])
    run = np.cumsum(new) - 1
    starts = np.flatnonzero(new)
    pos = np.arange(n) - starts[run]
    lengths = np.diff(np.append(starts, n))
    return pos, lengths[run], run


def _extract_rows(rs: pd.DataFrame, dataset: Dataset, schema: FeatureSchema,
                  min_steps: int) -> tuple[Samples | None, int]:
    """Samples of resampled rows (one or more whole recordings); also the skipped run count."""
    w = schema.window
    pos, length, run = _run_positions(rs)
    long_enough = length >= max(min_steps, w + 1)
    skipped_runs = int(np.unique(run[~long_enough]).size)
    # step t needs the window t-w+1..t and the action a_t (so frame t+1)
    ok = long_enough & (pos >= w - 1) & (pos <= length - 2)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return None, skipped_runs
    frame = compute_state(world_from_rows(rs, dataset.meta), schema)
    values = frame.values
    offs = np.arange(-w + 1, 1)
    act = rs[["action_ax", "action_ay"]].to_numpy(np.float64)
    has_next = pos[idx] + 1 <= length[idx] - 2
    nxt = np.where(has_next, idx + 1, idx)
    samples = Samples(
        schema=schema,
        states=values[idx[:, None] + offs],
        actions=act[idx].astype(np.float32),
        next_states=values[(idx + 1)[:, None] + offs],
        next_actions=act[nxt].astype(np.float32),
        has_next=has_next,
        gaps=frame.gaps[idx],
        closing_speeds=frame.closing_speeds[idx],
        recording_id=np.asarray(rs["recording_id"].iloc[idx], dtype=str),
        track_id=rs["track_id"].to_numpy(np.int64)[idx],
        frame=rs["frame"].to_numpy(np.int64)[idx],
        t=rs["t"].to_numpy(np.float64)[idx],
    )
    return samples, skipped_runs


def extract(dataset: Dataset, schema: FeatureSchema | None = None, *,
            min_steps: int = MIN_STEPS, progress: bool = True) -> tuple[Samples, ExtractReport]:
    """Samples of every vehicle of ``dataset`` and a report of what was skipped.

    Raises DataFormatError when no track yields a sample (never an empty result).
    """
    schema = schema or FeatureSchema()
    parts, report = extract_parts(dataset, schema, min_steps=min_steps, progress=progress)
    if not parts:
        raise no_samples(report, schema)
    return Samples.concat(parts), report


def no_samples(report: ExtractReport, schema: FeatureSchema) -> DataFormatError:
    """The error of a dataset without a single sample."""
    return DataFormatError(
        f"no samples: all {report.tracks} tracks are shorter than "
        f"{max(report.min_steps, schema.window + 1)} decision steps at "
        f"{schema.decision_rate_hz:g} Hz")


def extract_parts(dataset: Dataset, schema: FeatureSchema, *, min_steps: int = MIN_STEPS,
                  progress: bool = True) -> tuple[list[Samples], ExtractReport]:
    """The samples of each recording of ``dataset`` that has any (possibly none), and the
    report; what ``extract`` concatenates, and ``dlirl features`` writes part by part."""
    import pandas as pd

    no_lanes = [r for r, m in dataset.meta.recordings.items() if m.n_lanes < 1]
    if schema.lane_state and no_lanes:  # the lane values would be made up (as the simulator)
        raise SchemaError(f"the lane-state values need lane boundaries, but recording "
                          f"{no_lanes[0]!r} has none (use the paper-exact state, --no-lane-state)")
    rs = resample(dataset, schema.decision_rate_hz)
    parts: list[Samples] = []
    skipped_runs = 0
    rec = np.asarray(pd.factorize(rs["recording_id"])[0])
    bounds = np.flatnonzero(np.r_[True, rec[1:] != rec[:-1], True])
    chunks = list(itertools.pairwise(bounds.tolist()))
    for a, b in progress_bar(chunks, progress and len(chunks) >= 2, desc="features",
                             unit="recording"):
        part, sk = _extract_rows(rs.iloc[a:b].reset_index(drop=True), dataset, schema, min_steps)
        skipped_runs += sk
        if part is not None:
            parts.append(part)
    vehicles = rs[["recording_id", "track_id"]].drop_duplicates()
    n_tracks = len(vehicles)
    kept = np.unique(np.concatenate([p.vehicle_runs()[0] for p in parts])).size if parts else 0
    report = ExtractReport(tracks=n_tracks, tracks_skipped=n_tracks - kept,
                           segments_skipped=skipped_runs, decision_frames=len(rs),
                           samples=sum(len(p) for p in parts), min_steps=min_steps)
    return parts, report


def extract_samples(dataset: Dataset, schema: FeatureSchema | None = None, *,
                    min_steps: int = MIN_STEPS) -> Samples:
    """Samples of every vehicle of ``dataset`` (see ``extract`` for the skip report)."""
    return extract(dataset, schema, min_steps=min_steps, progress=False)[0]
