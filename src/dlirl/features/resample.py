"""Resampling to the decision rate, with velocities and actions the simulator reproduces.

CONTRACT WITH THE SIMULATOR: at the decision rate (dt = 1/rate) the velocity of every frame
but a track's first is the backward difference of the resampled positions,
``vx_t = (x_t - x_{t-1}) / dt`` (likewise vy), ``ax_prev_t = (vx_t - vx_{t-1}) / dt`` and the
action ``action_ax_t = (vx_{t+1} - vx_t) / dt`` (NaN at a track's last frame). Integrating
``v += a * dt; x += v * dt`` from a track's first frame therefore reproduces the log exactly.
A track's first frame keeps its native velocity shifted by half a step to match, ``vx_0 =
vx_native - ax_native * dt / 2`` (a backward difference is the mean velocity of the last step,
v(t - dt/2); without the shift a constant acceleration of 1 m/s² would show a first action of
0.5; data already at the decision rate, k = 1, such as rollouts, is taken to hold step-mean
velocities and is not shifted), and its native ax/ay as ax_prev/ay_prev.

Frames kept: every k-th native frame of each recording, k = frame_rate / rate (an integer, or
ConfigError), counted from the recording's first frame so that all vehicles of a recording share
the same decision frames. A track with missing frames is SPLIT: each contiguous run of decision
frames is its own ``segment`` (0, 1, ... within the track; track ids are kept), whose first
frame restarts the velocity as above and whose last frame has no action. Native ``ax``/``ay``
are kept as they were. Neighbour-id columns keep only neighbours present at the kept frame.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from dlirl.data.dataset import NEIGHBOUR_COLUMNS, Dataset, DatasetColumns
from dlirl.errors import ConfigError

if TYPE_CHECKING:  # pandas is imported where a frame is used (dlirl features: during its read)
    import pandas as pd

#: Columns that resample adds to the canonical ones.
RESAMPLED_COLUMNS = ("segment", "ax_prev", "ay_prev", "action_ax", "action_ay")


def decimation(frame_rate: float, rate_hz: float, *, recording: str = "") -> int:
    """Native frames per decision step; ConfigError unless frame_rate/rate_hz is an integer."""
    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise ConfigError(f"decision rate must be a positive number of Hz, got {rate_hz}")
    ratio = frame_rate / rate_hz
    k = round(ratio)
    if k < 1 or abs(ratio - k) > 1e-6 * max(ratio, 1.0):
        where = f"recording {recording!r}: " if recording else ""
        raise ConfigError(f"{where}frame rate {frame_rate:g} Hz is not an integer multiple of "
                          f"the decision rate {rate_hz:g} Hz")
    return int(k)


def resample(dataset: Dataset, rate_hz: float = 5.0) -> pd.DataFrame:
    """Canonical rows of ``dataset`` at ``rate_hz``, plus RESAMPLED_COLUMNS (see module doc).

    Rows come in the input's recording order, then by track_id and frame (canonical order
    in, canonical order out); vx/vy are replaced by the backward
    differences of the kept positions.
    """
    import pandas as pd

    df = dataset.tracks
    codes, names = pd.factorize(df["recording_id"])
    rec_all = np.asarray(codes, dtype=np.int64)
    rates = np.array([dataset.meta.recordings[str(r)].frame_rate for r in names])
    ks = np.array([decimation(fr, rate_hz, recording=str(r)) for fr, r in zip(rates, names)],
                  dtype=np.int64)
    frame_all = df["frame"].to_numpy(np.int64)
    keep = _at_decision_frames(rec_all, ks, frame_all)
    out = df if keep.all() else df.loc[keep].reset_index(drop=True)
    rec = rec_all[keep]
    tid = out["track_id"].to_numpy(np.int64)
    fr = frame_all[keep]
    # canonical order is (recording, track, frame); sort only if the input was not in it
    n = len(out)
    if n > 1:
        order_ok = np.all((rec[1:] > rec[:-1]) | ((rec[1:] == rec[:-1]) & (
            (tid[1:] > tid[:-1]) | ((tid[1:] == tid[:-1]) & (fr[1:] > fr[:-1])))))
        if not order_ok:
            order = np.lexsort((fr, tid, rec))
            out = out.iloc[order].reset_index(drop=True)
            rec, tid, fr = rec[order], tid[order], fr[order]
    k_row = ks[rec]
    dt = k_row / rates[rec]

    same_track = np.zeros(n, dtype=bool)
    if n > 1:
        same_track[1:] = (rec[1:] == rec[:-1]) & (tid[1:] == tid[:-1])
    cont = np.zeros(n, dtype=bool)  # row continues the previous one without a gap
    if n > 1:
        cont[1:] = same_track[1:] & (fr[1:] - fr[:-1] == k_row[1:])
    start = ~cont
    # segment number within the track: starts so far minus starts before the track began
    n_starts = np.cumsum(start)
    track_first = np.flatnonzero(~same_track)
    first_of_row = track_first[np.searchsorted(track_first, np.arange(n), side="right") - 1]
    segment = n_starts - n_starts[first_of_row]

    x = out["x"].to_numpy(np.float64)
    y = out["y"].to_numpy(np.float64)
    cols: dict[str, np.ndarray] = {"segment": segment.astype(np.int64)}
    for p, axis in ((x, "x"), (y, "y")):
        v_nat = out[f"v{axis}"].to_numpy(np.float64)
        a_nat = out[f"a{axis}"].to_numpy(np.float64)
        # a backward difference is the mean velocity over the last step, v(t - dt/2): the
        # first frame gets the same half-step shift, so constant acceleration stays exact
        # (not at k = 1: data at the decision rate already holds step-mean velocities)
        v = np.where(k_row > 1, v_nat - a_nat * dt / 2.0, v_nat)
        v[1:] = np.where(cont[1:], (p[1:] - p[:-1]) / dt[1:], v[1:])
        a_prev = a_nat.copy()
        a_prev[1:] = np.where(cont[1:], (v[1:] - v[:-1]) / dt[1:], a_nat[1:])
        action = np.full(n, np.nan)
        action[:-1] = np.where(cont[1:], (v[1:] - v[:-1]) / dt[:-1], np.nan)
        out[f"v{axis}"] = v
        cols[f"a{axis}_prev"] = a_prev
        cols[f"action_a{axis}"] = action
    for c in RESAMPLED_COLUMNS:
        out[c] = cols[c]
    _drop_absent_neighbours(out, rec)
    return out


def decision_rows(rows: DatasetColumns, rate_hz: float) -> np.ndarray:
    """Whether each row is at a decision frame of ``rate_hz``: the rows ``resample`` keeps,
    for ``Dataset.open(..., keep=...)`` to read only those (``resample`` of them is then
    ``resample`` of all: each recording's first frame stays)."""
    codes, names = rows.strings["recording_id"]
    ks = np.array([decimation(rows.meta.recordings[r].frame_rate, rate_hz, recording=r)
                   for r in names], dtype=np.int64)
    return _at_decision_frames(np.asarray(codes, dtype=np.int64), ks,
                               rows.numbers["frame"].astype(np.int64, copy=False))


def _at_decision_frames(rec: np.ndarray, ks: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Every ``ks[r]``-th frame of each recording r, counted from its first frame."""
    f0s = np.full(len(ks), np.iinfo(np.int64).max)
    np.minimum.at(f0s, rec, frame)
    return (frame - f0s[rec]) % ks[rec] == 0


def _drop_absent_neighbours(out: pd.DataFrame, rec: np.ndarray) -> None:
    """Set neighbour ids that have no row at the same (recording, frame) to 0, in place."""
    present = [c for c in NEIGHBOUR_COLUMNS if c in out.columns]
    if not present or len(out) == 0:
        return
    fr = out["frame"].to_numpy(np.int64)
    tid = out["track_id"].to_numpy(np.int64)
    f_lo = int(fr.min())
    f_span = int(fr.max()) - f_lo + 1
    t_span = int(max(tid.max(), max(int(out[c].max()) for c in present))) + 1
    base = (rec * f_span + (fr - f_lo)) * t_span
    keys = np.sort(base + tid)
    for c in present:
        ids = out[c].to_numpy(np.int64)
        q = base + np.maximum(ids, 0)
        i = np.minimum(np.searchsorted(keys, q), keys.size - 1)
        found = (ids > 0) & (keys[i] == q)
        out[c] = np.where(found, ids, 0)


def resample_dataset(dataset: Dataset, rate_hz: float = 5.0) -> Dataset:
    """``resample`` as a Dataset whose recordings' frame_rate is ``rate_hz``; frames are
    renumbered to decision steps, (native frame - recording's first frame) / k."""
    rows = resample(dataset, rate_hz)
    k = rows["recording_id"].map({r: decimation(m.frame_rate, rate_hz, recording=r)
                                  for r, m in dataset.meta.recordings.items()}).to_numpy()
    f0 = rows.groupby("recording_id")["frame"].transform("min").to_numpy()
    rows["frame"] = ((rows["frame"].to_numpy() - f0) // k).astype(np.int64)
    recs = {r: replace(m, frame_rate=float(rate_hz)) for r, m in dataset.meta.recordings.items()}
    return Dataset(tracks=rows, meta=replace(dataset.meta, recordings=recs))
