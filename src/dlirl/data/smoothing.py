"""Savitzky-Golay smoothing and differentiation of many tracks at once (no loop over tracks).

Used where a source's recorded speeds and accelerations are too noisy to use (NGSIM) or
missing (the built-in I-80 lane-1 data). Equivalent to ``scipy.signal.savgol_filter`` with
``mode="interp"`` applied to each contiguous segment: interior points use the filter's
convolution coefficients (one np.convolve pass over all rows), the first and last ``window // 2``
points of a segment the derivatives of the least-squares polynomial fitted to its first or
last ``window`` points (one batched solve for all segments). Segments shorter than the window
are fitted whole with a lower-order polynomial (order ``min(polyorder, n - 2)``, at least 1),
batched per length; one-row segments get NaN derivatives for the caller to fill.
"""

from __future__ import annotations

from math import factorial

import numpy as np


def segment_starts(keys: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Start row of each contiguous segment in rows sorted by (key, frame): a new segment
    starts where the key changes or the frame does not advance by exactly one."""
    n = len(frames)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    brk = (keys[1:] != keys[:-1]) | (np.diff(frames) != 1)
    return np.r_[0, np.flatnonzero(brk) + 1].astype(np.int64)


def _basis(t: np.ndarray, order: int, deriv: int) -> np.ndarray:
    """[len(t), order+1]: d^deriv/dt^deriv of t**j for j = 0..order."""
    out = np.zeros((len(t), order + 1))
    for j in range(deriv, order + 1):
        out[:, j] = factorial(j) / factorial(j - deriv) * t ** (j - deriv)
    return out


def savgol_tracks(values: np.ndarray, starts: np.ndarray, *, window: int = 21,
                  polyorder: int = 3, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smoothed values, first and second derivatives of ``values`` ([n] or [n, c], rows of
    consecutive segments beginning at ``starts``, sampled every ``dt`` s)."""
    if window % 2 == 0 or window <= polyorder:
        raise ValueError("window must be odd and larger than polyorder")
    vals = np.asarray(values, dtype=np.float64)
    squeeze = vals.ndim == 1
    v2 = vals[:, None] if squeeze else vals
    n, c = v2.shape
    outs = [np.full((n, c), np.nan) for _ in range(3)]
    lengths = np.diff(np.r_[starts, n]).astype(np.int64)
    h = window // 2
    full = lengths >= window
    if full.any() and n >= window:
        seg_of_row = np.repeat(np.arange(len(starts)), lengths)
        pos_in_seg = np.arange(n) - starts[seg_of_row]
        interior = full[seg_of_row] & (pos_in_seg >= h) & (pos_in_seg < lengths[seg_of_row] - h)
        rows = np.flatnonzero(interior)
        from scipy.signal import savgol_coeffs  # here: scipy.signal costs ~1 s to import

        for d in range(3):
            coef = savgol_coeffs(window, polyorder, deriv=d, delta=dt, use="dot")
            for j in range(c):  # valid[k] = sum_w coef[w] * v[k + w], centred on row k + h
                valid = np.convolve(v2[:, j], coef[::-1], mode="valid")
                outs[d][rows, j] = valid[rows - h]
        # edges: polynomial through the first / last `window` points of each long segment
        fs = starts[full]
        tt = np.arange(window) * dt
        pinv = np.linalg.pinv(_basis(tt, polyorder, 0))  # [p+1, window]
        for block_start, eval_idx in ((fs, np.arange(h)),
                                      (fs + lengths[full] - window, np.arange(window - h, window))):
            idx = block_start[:, None] + np.arange(window)[None, :]  # [s, window]
            coefs = np.einsum("pw,swc->spc", pinv, v2[idx])
            target = block_start[:, None] + eval_idx[None, :]
            for d in range(3):
                e = _basis(tt[eval_idx], polyorder, d)  # [h, p+1]
                outs[d][target] = np.einsum("hp,spc->shc", e, coefs)
    for length in np.unique(lengths[(lengths < window) & (lengths >= 2)]):
        ss = starts[lengths == length]
        order = 1 if length == 2 else min(polyorder, int(length) - 2)
        tt = np.arange(length) * dt
        idx = ss[:, None] + np.arange(length)[None, :]
        coefs = np.einsum("pw,swc->spc", np.linalg.pinv(_basis(tt, order, 0)), v2[idx])
        for d in range(3):
            outs[d][idx] = np.einsum("hp,spc->shc", _basis(tt, order, d), coefs)
    single = starts[lengths == 1]
    outs[0][single] = v2[single]
    if squeeze:
        return outs[0][:, 0], outs[1][:, 0], outs[2][:, 0]
    return outs[0], outs[1], outs[2]
