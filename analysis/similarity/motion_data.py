"""Hand-motion sequences for the similarity model: FPHA files and the simulator's motion model.

A :class:`Motion` is one action performed once: ``(T, 21, 3)`` metres in MediaPipe's joint order,
with its action label and who performed it. FPHA (Garcia-Hernando et al., CVPR 2018) stores
``Subject_*/<action>/<seq>/skeleton.txt``: per line a frame index and 21 x (x, y, z) in
millimetres, in FPHA's own joint order (wrist; the five MCPs; then PIP, DIP, TIP finger by
finger), converted here at load time.
"""

from __future__ import annotations

import io
import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recorder.config import Procedure
from recorder.errors import AsmcheckError
from recorder.file_reading import read_text

logger = logging.getLogger(__name__)

# MediaPipe joint j is FPHA joint FPHA_TO_MEDIAPIPE[j]: wrist; thumb base (FPHA "thumb MCP", MediaPipe CMC),
# thumb PIP/DIP/TIP (MediaPipe MCP/IP/TIP); then per finger its MCP and PIP, DIP, TIP.
FPHA_TO_MEDIAPIPE = np.array([0, 1, 6, 7, 8, 2, 9, 10, 11, 3, 12, 13, 14, 4, 15, 16, 17, 5, 18, 19, 20])


#: the label suffix of an action done with the wrong motion (:func:`analysis.verdict.motion_sources.load_sessions`, ``sim:N``)
WRONG_MOTION = "-wrong-motion"


@dataclass(frozen=True)
class Motion:
    """One performance of an action.

    Attributes
    ----------
    joints
        ``(T, 21, 3)`` metres, MediaPipe joint order; NaN where a joint is unknown.
    action
        Action label (FPHA: the action folder name; sessions: the procedure's action id as text).
    subject
        Who performed it (FPHA: ``Subject_3``; sessions: the session folder name).
    source
        The file or session it came from.
    clean
        A simulated motion's true ``(T, 21, 3)`` joints before ``noise`` made ``joints`` (``None``
        otherwise): training draws fresh noise on them every epoch.
    noise
        The fusion-like noise ``joints`` carry (:class:`SimulatedNoise`), or ``None``.
    """

    joints: np.ndarray
    action: str
    subject: str
    source: str
    clean: np.ndarray | None = None
    noise: SimulatedNoise | None = None

    @property
    def frames(self) -> int:
        return int(self.joints.shape[0])


def read_fpha_skeleton(path: Path) -> np.ndarray:
    """One FPHA ``skeleton.txt`` as ``(T, 21, 3)`` metres in MediaPipe's joint order.

    Raises
    ------
    AsmcheckError
        The file is empty or not 1 + 63 numbers per line.
    """
    text = read_text(path, AsmcheckError)
    if not text.strip():
        raise AsmcheckError(path, "empty")
    try:
        data = np.loadtxt(io.StringIO(text), dtype=float, ndmin=2)
    except ValueError as exc:
        raise AsmcheckError(path, f"not an FPHA skeleton file ({exc})") from None
    if data.shape[1] != 64:
        raise AsmcheckError(path, f"expected 64 values per line (frame index + 21 x 3), got {data.shape[1]}")
    joints = data[:, 1:].reshape(-1, 21, 3) / 1000.0
    return joints[:, FPHA_TO_MEDIAPIPE]


def load_fpha(root: Path, subjects: list[str] | None = None) -> list[Motion]:
    """Every sequence under an FPHA ``Hand_pose_annotation_v1`` folder (or a folder holding one).

    ``subjects`` (e.g. ``["Subject_1"]``) limits the subjects; empty or broken files are skipped
    with a warning naming them.
    """
    root = Path(root)
    if (root / "Hand_pose_annotation_v1").is_dir():
        root = root / "Hand_pose_annotation_v1"
    if not root.is_dir():
        raise AsmcheckError(root, "not a folder")
    subject_dirs = sorted((d for d in root.iterdir() if d.is_dir() and re.fullmatch(r"Subject_\d+", d.name)), key=lambda d: int(d.name.split("_")[1]))
    if subjects is not None:
        subject_dirs = [d for d in subject_dirs if d.name in subjects]
    if not subject_dirs:
        raise AsmcheckError(root, "has no Subject_<n> folders (expected FPHA's Hand_pose_annotation_v1 layout)")
    out = []
    skipped = []
    for sd in subject_dirs:
        for path in sorted(sd.glob("*/*/skeleton.txt")):
            try:
                joints = read_fpha_skeleton(path)
            except AsmcheckError as exc:
                skipped.append(exc.message)
                continue
            out.append(Motion(joints, path.parent.parent.name, sd.name, str(path)))
    for message in skipped:
        logger.warning("skipped %s", message)
    if not out:
        raise AsmcheckError(root, "no readable skeleton.txt files")
    return out


#: where the actions step cuts an action of an analysed session, against the simulator's truth (median
#: over 129 actions of 30 analysed sessions): it starts 0.75 s before the grasp (the hand enters the
#: part's work area) and ends 0.05 s after the release starts (the stage change is confirmed)
CUT_LEAD_S = 0.75
CUT_LAG_S = 0.05


@dataclass(frozen=True)
class SimulatedNoise:
    """How simulated true motions are made to look like fused MediaPipe keypoints of rendered sessions.

    The defaults follow the errors of fused, smoothed keypoints against the simulator's truth on
    analysed sessions: the wrist off by about 20 mm (median), correlated over about three
    frame sets, with bursts of 5-20 cm; the joints relative to the wrist off by about 25-40 mm;
    gaps without a hand of up to 10 frame sets.

    Attributes
    ----------
    wrist_mm
        Per frame and axis, on the whole hand, smoothed over ``corr_frames`` (the fused wrist's error).
    joint_mm
        Per frame, joint and axis, smoothed over ``corr_frames`` (the landmarks' error on the hand's shape).
    bias_mm
        Per action, joint and axis, constant (a landmark placed consistently off on this hand).
    burst_rate
        Bursts of a gross error per frame: the whole hand off by ``burst_mm`` (per axis) for 3-8 frames.
    burst_mm
        Size of a burst, per axis.
    gap_rate
        Gaps without a fused hand per frame (NaN frames, 2-10 long).
    corr_frames
        Correlation length of the per-frame errors (a moving average over this many frames).
    cut_s
        Jitter of the action's start and end (where the analysis cuts it), seconds.
    """

    wrist_mm: float = 15.0
    joint_mm: float = 15.0
    bias_mm: float = 10.0
    burst_rate: float = 0.03
    burst_mm: float = 60.0
    gap_rate: float = 0.03
    corr_frames: int = 3
    cut_s: float = 0.3


def _correlated(rng: np.random.Generator, shape: tuple[int, ...], sigma: float, frames: int) -> np.ndarray:
    """Gaussian noise ``shape`` (time first) with standard deviation ``sigma``, moving-averaged over ``frames`` along time."""
    if frames <= 1:
        return rng.normal(0, sigma, shape)
    raw = rng.normal(0, sigma * np.sqrt(frames), (shape[0] + frames - 1, *shape[1:]))
    c = np.cumsum(raw, axis=0)
    c = np.concatenate([np.zeros((1, *shape[1:])), c], axis=0)
    return (c[frames:] - c[:-frames]) / frames


def add_fusion_noise(X: np.ndarray, noise: SimulatedNoise, rng: np.random.Generator) -> np.ndarray:
    """``(T, 21, 3)`` true joints (metres) with errors like fused keypoints' (:class:`SimulatedNoise`); gap frames are NaN."""
    T = len(X)
    out = X + _correlated(rng, (T, 1, 3), noise.wrist_mm / 1000, noise.corr_frames)
    out = out + _correlated(rng, (T, 21, 3), noise.joint_mm / 1000, noise.corr_frames) + rng.normal(0, noise.bias_mm / 1000, (1, 21, 3))
    for _ in range(rng.poisson(noise.burst_rate * T)):
        i, n = int(rng.integers(T)), int(rng.integers(3, 9))
        ramp = np.sin(np.linspace(0, np.pi, n))[: T - i, None, None]
        out[i : i + n] += ramp * rng.normal(0, noise.burst_mm / 1000, (1, 1, 3))
    for _ in range(rng.poisson(noise.gap_rate * T)):
        i = int(rng.integers(1, max(2, T - 1)))
        out[i : min(T - 1, i + int(rng.integers(2, 11)))] = np.nan  # never the first or last frame: the span stays the action's
    return out


def simulated_motions(
    n_sessions: int, seed: int = 0, fps: float = 10.0, wrong_share: float = 0.5, noise: SimulatedNoise | None = None, procedure: Procedure | None = None
) -> list[Motion]:
    """Actions of ``n_sessions`` simulated sessions straight from the simulator's motion model (nothing is rendered).

    Session ``i`` has operator ``i`` (hand shape, speed, style) and, with probability
    ``wrong_share``, one action done with the wrong motion (labelled ``<id>-wrong-motion``, as
    :func:`analysis.verdict.motion_sources.load_sessions` does). Each action is cut as the analysis cuts it (with jitter), sampled at
    ``fps`` and perturbed by ``noise`` (default :class:`SimulatedNoise`; gaps are NaN frames, as
    :func:`fused_span` keeps them); labels are the action ids, subjects the session names.
    """
    from recorder.config import load_procedure
    from recorder.sim.motion import OperatorStyle, action_windows, build_timeline, hand_joints
    from recorder.sim.scene import Station

    procedure = load_procedure() if procedure is None else procedure
    noise = SimulatedNoise() if noise is None else noise
    rng = np.random.default_rng([seed, 101])
    out: list[Motion] = []
    for i in range(n_sessions):
        deviation = "wrong-motion" if rng.random() < wrong_share else "none"
        station = Station.build(procedure, np.random.default_rng([seed, i, 2]))
        timeline = build_timeline(procedure, station, OperatorStyle.sample(i), deviation, np.random.default_rng([seed, i, 3]))
        wrong = {str(d["action"]) for d in timeline.deviations if d["mode"] == "wrong-motion"}
        for action, _, start, end in action_windows(timeline, lead_s=CUT_LEAD_S, lag_s=CUT_LAG_S):
            start = max(0.0, start + rng.uniform(-noise.cut_s, noise.cut_s))
            end = min(timeline.duration, end + rng.uniform(-noise.cut_s, noise.cut_s))
            t = np.arange(start, end, 1.0 / fps)
            clean = hand_joints(timeline, t)
            label = f"{action}{WRONG_MOTION}" if str(action) in wrong else str(action)
            out.append(Motion(add_fusion_noise(clean, noise, rng), label, f"sim{i:03d}", f"sim:{seed}/{i}#action{action}", clean, noise))
    return out


#: a frame has the hand when at least this share of its 21 joints are fused (17 of 21): a hand seen by one
#: view is placed with the Kinect's depth, which gates out the joints it cannot read (an occluded
#: fingertip), and the model's normalisation interpolates such joints over time (:func:`analysis.similarity.features.fill_gaps`)
HAND_JOINT_SHARE = 0.8


def hand_frames(joints: np.ndarray) -> np.ndarray:
    """``(T, 21, 3)`` joints -> ``(T,)`` bool: frames with at least :data:`HAND_JOINT_SHARE` of the joints fused."""
    return np.mean(np.all(np.isfinite(joints), axis=2), axis=1) >= HAND_JOINT_SHARE


def fused_span(joints: np.ndarray) -> np.ndarray:
    """``(T, 21, 3)`` joints from the first to the last frame with the hand (:func:`hand_frames`).

    Frames in between without a fused hand stay NaN, so that the motion keeps its timing (the
    model's normalisation interpolates them, :func:`analysis.similarity.features.fill_gaps`); leaving them
    out would join the two sides of a gap as if no time had passed. Empty when no frame has the hand.
    """
    full = np.flatnonzero(hand_frames(joints))
    return joints[full[0] : full[-1] + 1] if len(full) else joints[:0]


def common_spans(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Two motions of one action, each kept only at the times of the action where both have the hand.

    ``a`` ``(Ta, 21, 3)`` and ``b`` ``(Tb, 21, 3)`` cover the action's whole frame-set range (NaN
    where not fused), each in its own time: the action's start is share 0 of it, its end share 1.
    A frame of one is blanked (NaN) where the other has no hand (:func:`hand_frames`) at the same
    share of the action, and each is then cut to its first and last frame with the hand
    (:func:`fused_span`). So a motion whose reach was not seen is compared with the rest of the
    other, not with its whole, and a gap in either is interpolated the same way in both. Returns the
    two cuts and the share of the action's time where both have the hand (0: none; the cuts are then
    empty).
    """

    def other_has_hand(x: np.ndarray, other: np.ndarray) -> np.ndarray:
        """``(len(x),)``: whether ``other`` has the hand at the share of the action at each frame's middle."""
        at = np.minimum(((np.arange(len(x)) + 0.5) / len(x) * len(other)).astype(int), len(other) - 1)
        return hand_frames(other)[at]

    if not len(a) or not len(b):
        return a[:0], b[:0], 0.0
    both_a, both_b = hand_frames(a) & other_has_hand(a, b), hand_frames(b) & other_has_hand(b, a)
    if not both_a.any() or not both_b.any():
        return a[:0], b[:0], 0.0
    a, b = np.where(both_a[:, None, None], a, np.nan), np.where(both_b[:, None, None], b, np.nan)
    return fused_span(a), fused_span(b), float(both_a.mean())


def comparable_cuts(a: np.ndarray, b: np.ndarray, min_share: float) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`common_spans` of two motions of one action, or ``None`` where they share less than
    ``min_share`` of its time or a cut has too little hand data to score (:func:`scorable`)."""
    ca, cb, shared = common_spans(a, b)
    return (ca, cb) if shared >= min_share and scorable(ca) and scorable(cb) else None


def fused_count(joints: np.ndarray) -> int:
    """Frames of ``(T, 21, 3)`` joints with the hand (:func:`hand_frames`)."""
    return int(hand_frames(joints).sum())


def unfused_joints(joints: np.ndarray) -> np.ndarray:
    """Indices of the joints of ``(T, 21, 3)`` fused in none of its frames with the hand: nothing to
    interpolate them from, so a motion with any cannot be scored."""
    seen = np.any(np.all(np.isfinite(joints[hand_frames(joints)]), axis=2), axis=0)
    return np.flatnonzero(~seen)


def scorable(joints: np.ndarray, min_frames: int = 2) -> bool:
    """Whether ``(T, 21, 3)`` joints have at least ``min_frames`` frames with the hand and every joint in one of them."""
    return fused_count(joints) >= min_frames and not len(unfused_joints(joints))
