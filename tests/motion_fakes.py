"""Synthetic hand motions of two kinds, and FPHA skeleton files written from them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from analysis.similarity.motion_data import FPHA_TO_MEDIAPIPE, Motion


def hand(rng: np.random.Generator) -> np.ndarray:
    """A plausible static right hand ``(21, 3)`` metres (wrist at the origin, fingers along +x)."""
    base = np.zeros((21, 3))
    for f, y in enumerate((-0.03, -0.015, 0.0, 0.015, 0.03)):
        for k in range(4):
            base[1 + 4 * f + k] = [0.03 + 0.02 * k + (0.04 if k and f else 0.0), y, 0.0]
    return base + rng.normal(0, 0.001, base.shape)


def motion(kind: int, T: int, rng: np.random.Generator, subject: str = "S") -> Motion:
    """``T`` frames of class 0 (the hand moves along x) or class 1 (it circles in the y-z plane), labelled ``action<kind>``."""
    t = np.linspace(0, 1, T)[:, None]
    path = np.hstack([0.2 * t, 0 * t, 0 * t]) if kind == 0 else np.hstack([0 * t, 0.1 * np.sin(2 * np.pi * t), 0.1 * np.cos(2 * np.pi * t)])
    joints = hand(rng)[None] + path[:, None, :] + rng.normal(0, 0.002, (T, 21, 3))
    return Motion(joints + np.array([0.1, 0.2, 0.5]), f"action{kind}", subject, "synthetic")


def write_fpha(root: Path, motions: list[Motion]) -> None:
    """Write motions as FPHA annotations: ``root/Hand_pose_annotation_v1/SUBJECT/ACTION/N/skeleton.txt`` (millimetres, FPHA joint order)."""
    inverse = np.argsort(FPHA_TO_MEDIAPIPE)
    for i, m in enumerate(motions):
        d = root / "Hand_pose_annotation_v1" / m.subject / m.action / str(i)
        d.mkdir(parents=True)
        fpha = m.joints[:, inverse] * 1000.0
        rows = np.hstack([np.arange(len(fpha))[:, None], fpha.reshape(len(fpha), 63)])
        np.savetxt(d / "skeleton.txt", rows, fmt=["%04d"] + ["%.4f"] * 63)
