"""Array code for action similarity (thesis 3.3): normalisation, pairs, the DTW baseline, metrics.

Everything here is numpy; the Transformer Siamese model is in :mod:`analysis.similarity.model`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from analysis.similarity.motion_data import WRONG_MOTION, Motion
from recorder.arrays import check_shape
from recorder.errors import AsmcheckError

FEATURES = 63


@dataclass(frozen=True)
class Normalisation:
    """How a ``(T, 21, 3)`` motion becomes model input.

    Attributes
    ----------
    frame
        ``wrist_trajectory`` (default): the hand's shape relative to its wrist in every frame
        (20 x 3) plus the wrist's path relative to its first position (3); ``wrist``: every joint
        relative to the wrist of its own frame (the wrist row stays zero; the thesis's choice,
        which discards where the hand goes).
    scale
        Divide by the hand's size (median wrist-to-middle-MCP length over the motion).
    rotate
        Rotate the whole motion into the first frame's palm frame (wrist -> middle MCP, palm normal),
        so the camera or headset orientation drops out.
    length
        ``resample``: linear resampling to ``frames`` (no padding, every frame valid);
        ``pad``: the thesis's zero-pad / truncate to ``frames``, with a mask of the real frames.
    frames
        The fixed length.
    """

    frame: Literal["wrist_trajectory", "wrist"] = "wrist_trajectory"
    scale: bool = True
    rotate: bool = False
    length: Literal["resample", "pad"] = "resample"
    frames: int = 32


THESIS_NORMALISATION = Normalisation(frame="wrist", scale=False, rotate=False, length="pad", frames=100)


def fill_gaps(joints: np.ndarray) -> np.ndarray:
    """``(T, 21, 3)`` with NaN joints linearly interpolated over time (ends held); all-NaN joints stay NaN."""
    out = np.array(joints, float)
    T = len(out)
    t = np.arange(T)
    flat = out.reshape(T, -1)
    for c in np.flatnonzero(~np.all(np.isfinite(flat), axis=0)):  # per coordinate column, not per frame
        ok = np.isfinite(flat[:, c])
        if ok.any():
            flat[:, c] = np.interp(t, t[ok], flat[ok, c])
    return out


def palm_rotation(joints: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation taking world vectors into the palm frame of one ``(21, 3)`` pose:
    x from the wrist to the middle MCP, z normal to the palm (index MCP x little MCP side)."""
    x = joints[9] - joints[0]
    x = x / np.linalg.norm(x)
    side = joints[5] - joints[17]
    z = np.cross(x, side)
    z = z / np.linalg.norm(z)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def resample(x: np.ndarray, n: int) -> np.ndarray:
    """``(T, ...)`` linearly resampled to ``(n, ...)`` over the same time span."""
    T = len(x)
    if T == 1:
        return np.repeat(x, n, axis=0)
    pos = np.linspace(0.0, T - 1, n)
    i0 = np.clip(np.floor(pos).astype(int), 0, T - 2)
    w = (pos - i0).reshape(-1, *([1] * (x.ndim - 1)))
    return x[i0] * (1 - w) + x[i0 + 1] * w


def features(joints: np.ndarray, norm: Normalisation) -> tuple[np.ndarray, np.ndarray]:
    """One motion ``(T, 21, 3)`` metres -> ``(frames, 63)`` features and ``(frames,)`` bool mask of real frames."""
    check_shape("joints", joints, ("T", 21, 3))
    j = fill_gaps(joints)
    if not np.all(np.isfinite(j)):
        raise ValueError("a joint is missing in every frame of the motion")
    wrist = j[:, :1]
    if norm.rotate:
        j = j @ palm_rotation(j[0]).T
        wrist = j[:, :1]
    rel = j - wrist
    if norm.frame == "wrist_trajectory":
        f = np.concatenate([rel[:, 1:].reshape(len(j), 60), (wrist[:, 0] - wrist[0, 0])], axis=1)
    else:
        f = rel.reshape(len(j), 63)
    if norm.scale:
        f = f / np.median(np.linalg.norm(j[:, 9] - j[:, 0], axis=1))
    if norm.length == "resample":
        return resample(f, norm.frames).astype(np.float32), np.ones(norm.frames, bool)
    out = np.zeros((norm.frames, FEATURES), np.float32)
    n = min(len(f), norm.frames)
    out[:n] = f[:n]
    mask = np.zeros(norm.frames, bool)
    mask[:n] = True
    return out, mask


def batch_features(motions: Sequence[Motion], norm: Normalisation) -> tuple[np.ndarray, np.ndarray]:
    """``(N, frames, 63)`` features and ``(N, frames)`` masks of many motions."""
    pairs = [features(m.joints, norm) for m in motions]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


def draw_pairs(labels: Sequence[str], n_pairs: int, rng: np.random.Generator, wrong_share: float = 0.0) -> np.ndarray:
    """``(n_pairs, 3)`` int rows ``i, j, same`` over items with these labels: half same-label pairs
    (two different items of one label), half different-label pairs, in random order.

    ``wrong_share`` of the different pairs are, where the labels have any, an action against the same
    action done with the wrong motion (``<id>`` against ``<id>-wrong-motion``): the pairs a verdict
    decides (an action is only ever scored against its own template), which pairs of different
    actions seldom are.

    Raises
    ------
    AsmcheckError
        Where the labels make no such pairs: fewer than two labels, or no label with two items.
    """
    labels = np.asarray(labels)
    by = {lab: np.flatnonzero(labels == lab) for lab in np.unique(labels)}
    multi = [lab for lab, idx in by.items() if len(idx) >= 2]
    if not multi or len(by) < 2:
        raise AsmcheckError(
            None, f"too few actions to pair: {len(labels)} sequence(s) of {len(by)} action(s); need two actions, one of them with two sequences"
        )
    n_same = n_pairs // 2
    rows = []
    for _ in range(n_same):
        i, j = rng.choice(by[multi[rng.integers(len(multi))]], 2, replace=False)
        rows.append((i, j, 1))
    wrong = [(lab.removesuffix(WRONG_MOTION), lab) for lab in by if lab.endswith(WRONG_MOTION) and lab.removesuffix(WRONG_MOTION) in by]
    n_wrong = round(wrong_share * (n_pairs - n_same)) if wrong else 0
    for _ in range(n_wrong):
        right, bad = wrong[rng.integers(len(wrong))]
        i, j = rng.choice(by[right]), rng.choice(by[bad])
        rows.append((i, j, 0) if rng.random() < 0.5 else (j, i, 0))
    N = len(labels)
    while len(rows) < n_pairs:
        i, j = rng.integers(N, size=2)
        if labels[i] != labels[j]:
            rows.append((i, j, 0))
    out = np.array(rows, np.int64)
    return out[rng.permutation(len(out))]


def dtw_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dynamic-time-warping distance of ``P`` pairs of equal-length sequences ``(P, L, F)``,
    Euclidean frame cost, normalised by ``2 L``; vectorised over pairs (the recursion runs over the
    ``L x L`` cells once, for all pairs together)."""
    check_shape("a", a, ("P", "L", "F"))
    check_shape("b", b, a.shape)
    P, L, _ = a.shape
    cost = np.linalg.norm(a[:, :, None, :] - b[:, None, :, :], axis=-1)  # (P, L, L)
    D = np.full((P, L + 1, L + 1), np.inf)
    D[:, 0, 0] = 0.0
    for i in range(1, L + 1):
        for j in range(1, L + 1):
            D[:, i, j] = cost[:, i - 1, j - 1] + np.minimum(np.minimum(D[:, i - 1, j], D[:, i, j - 1]), D[:, i - 1, j - 1])
    return D[:, L, L] / (2 * L)


def best_threshold(scores: np.ndarray, same: np.ndarray) -> float:
    """The threshold on ``scores`` (higher = more similar) with the best accuracy on these pairs."""
    s = np.sort(np.unique(scores))
    candidates = np.concatenate([[s[0] - 1e-9], (s[1:] + s[:-1]) / 2, [s[-1] + 1e-9]])
    acc = [(np.asarray(same, bool) == (scores > c)).mean() for c in candidates]
    return float(candidates[int(np.argmax(acc))])


def pair_metrics(scores: np.ndarray, same: np.ndarray, threshold: float) -> dict[str, float]:
    """Accuracy and F1 at ``threshold`` and ROC-AUC (threshold-free) of similarity scores."""
    same = np.asarray(same, bool)
    pred = scores > threshold
    tp, fp, fn = np.sum(pred & same), np.sum(pred & ~same), np.sum(~pred & same)
    f1 = 2 * tp / max(1, 2 * tp + fp + fn)
    order = np.argsort(scores, kind="stable")
    ranks = np.empty(len(scores))
    ranks[order] = np.arange(1, len(scores) + 1)
    for v in np.unique(scores):  # average ranks of ties
        tie = scores == v
        ranks[tie] = ranks[tie].mean()
    n_pos, n_neg = same.sum(), (~same).sum()
    auc = (ranks[same].sum() - n_pos * (n_pos + 1) / 2) / max(1, n_pos * n_neg)
    return {"accuracy": float((pred == same).mean()), "f1": float(f1), "auc": float(auc), "threshold": float(threshold)}
