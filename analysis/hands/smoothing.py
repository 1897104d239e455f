"""Temporal smoothing of 3D keypoints (thesis 3.1.4) and a stronger alternative.

- ``trailing-mean``: the thesis's sliding mean over the last W frame sets, invalid frames skipped with
  the denominator adjusted, a shorter window at the start, computed with running sums (the
  recursive update) in one array pass.
- ``savgol``: a centred Savitzky-Golay filter (order 2, window 2W-1) over each valid run, short
  gaps bridged by linear interpolation first.

Gaps (runs of NaN) longer than ``max_gap`` frame sets are never filled: they stay NaN and are
flagged; shorter gaps may be bridged, and those samples are flagged as interpolated.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter

from recorder.arrays import check_shape


def gap_lengths(valid: np.ndarray) -> np.ndarray:
    """For ``(T, ...)`` bool validity, the length of the invalid run each invalid sample is in (0 if valid)."""
    T = valid.shape[0]
    flat = valid.reshape(T, -1)
    out = np.zeros(flat.shape, int)
    for c in range(flat.shape[1]):  # per joint coordinate series; T is the long axis
        v = flat[:, c]
        edges = np.flatnonzero(np.diff(np.concatenate([[1], v.astype(int), [1]])))
        for s, e in zip(edges[::2], edges[1::2]):
            out[s:e, c] = e - s
    return out.reshape(valid.shape)


def trailing_mean(X: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last ``window`` frames, skipping NaN (``(T, ...)`` in, same out)."""
    valid = np.isfinite(X)
    S = np.cumsum(np.where(valid, X, 0.0), axis=0)
    C = np.cumsum(valid, axis=0)
    S = np.concatenate([np.zeros_like(S[:1]), S])
    C = np.concatenate([np.zeros_like(C[:1]), C])
    hi = np.arange(1, X.shape[0] + 1)
    lo = np.maximum(0, hi - window)
    num = S[hi] - S[lo]
    den = C[hi] - C[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def _interpolate_short_gaps(X: np.ndarray, max_gap: int) -> np.ndarray:
    out = X.copy()
    T = X.shape[0]
    flat = out.reshape(T, -1)
    gaps = gap_lengths(np.isfinite(X)).reshape(T, -1)
    t = np.arange(T)
    for c in range(flat.shape[1]):
        v = np.isfinite(flat[:, c])
        if v.sum() < 2:
            continue
        fill = ~v & (gaps[:, c] <= max_gap) & (t > np.flatnonzero(v)[0]) & (t < np.flatnonzero(v)[-1])
        flat[fill, c] = np.interp(t[fill], t[v], flat[v, c])
    return out


def savgol_smooth(X: np.ndarray, window: int, max_gap: int) -> np.ndarray:
    """Centred Savitzky-Golay (order 2, window ``2 * window - 1``) per valid run, short gaps bridged."""
    filled = _interpolate_short_gaps(X, max_gap)
    out = np.full_like(X, np.nan)
    T = X.shape[0]
    flat_in = filled.reshape(T, -1)
    flat_out = out.reshape(T, -1)
    length = max(3, 2 * window - 1)
    valid = np.isfinite(flat_in)
    for c in range(flat_in.shape[1]):
        edges = np.flatnonzero(np.diff(np.concatenate([[0], valid[:, c].astype(int), [0]])))
        for s, e in zip(edges[::2], edges[1::2]):
            seg = flat_in[s:e, c]
            if e - s >= length:
                flat_out[s:e, c] = savgol_filter(seg, length, 2, mode="interp")
            else:
                flat_out[s:e, c] = seg
    return out


def smooth(X: np.ndarray, method: str, window: int, max_gap: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smooth ``(T, J, 3)`` keypoints.

    Returns
    -------
    smoothed ``(T, J, 3)``, interpolated ``(T, J)`` (was NaN, now bridged), long_gap ``(T, J)``
    (NaN inside a gap longer than ``max_gap``, left NaN).
    """
    check_shape("X", X, ("T", "J", 3))
    raw_valid = np.all(np.isfinite(X), axis=2)
    long_gap = ~raw_valid & (gap_lengths(raw_valid) > max_gap)
    if method == "none":
        out = X.copy()
    elif method == "trailing-mean":
        out = trailing_mean(X, window)
    elif method == "savgol":
        out = savgol_smooth(X, window, max_gap)
    else:
        raise ValueError(f"unknown smoothing method {method!r}")
    out[long_gap] = np.nan
    interpolated = ~raw_valid & np.all(np.isfinite(out), axis=2)
    return out, interpolated, long_gap
