"""A kinematic right hand with MediaPipe's 21 joints, and its solid rendering.

Hand frame (metres): origin at the wrist landmark; +y from the wrist towards the middle finger,
+z out of the palm, +x towards the thumb side (for a right hand, x = y cross z). Fingers flex
towards +z (the palm side).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from recorder.sim.raycast import Capsules, Material

HAND_ID = 100
FOREARM_ID = 101

# MediaPipe joint index of (MCP, PIP, DIP, TIP) per finger; thumb is (CMC, MCP, IP, TIP).
FINGERS = {"thumb": (1, 2, 3, 4), "index": (5, 6, 7, 8), "middle": (9, 10, 11, 12), "ring": (13, 14, 15, 16), "little": (17, 18, 19, 20)}

# Adult right hand, metres (after Buryanov & Kotiuk 2010 / typical MediaPipe landmark spacing).
_BASE = {  # position of the first joint in the hand frame
    "thumb": (0.022, 0.028, 0.008),
    "index": (0.024, 0.088, 0.0),
    "middle": (0.006, 0.090, 0.0),
    "ring": (-0.011, 0.085, 0.0),
    "little": (-0.027, 0.077, 0.0),
}
_BONES = {  # lengths of the three segments after the first joint
    "thumb": (0.040, 0.032, 0.027),
    "index": (0.040, 0.024, 0.020),
    "middle": (0.045, 0.028, 0.021),
    "ring": (0.042, 0.027, 0.020),
    "little": (0.032, 0.019, 0.018),
}
_RADII = {"thumb": 0.0105, "index": 0.0092, "middle": 0.0095, "ring": 0.0088, "little": 0.0077}
_SPLAY = {"thumb": 0.0, "index": 0.06, "middle": 0.0, "ring": -0.07, "little": -0.15}  # rad about +z
# the palm's capsules (metres, for the middle finger's radius in _RADII): wrist to knuckles (5), between the knuckles (3),
# across the middle (3), the middle to the knuckles (4)
_PALM_RADII = np.array([0.0125, 0.0125, 0.0120, 0.0110, 0.0125, 0.0105, 0.0100, 0.0095, 0.0130, 0.0130, 0.0125, 0.0110, 0.0110, 0.0105, 0.0095])


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    x, y, z = axis
    c, s, C = np.cos(angle), np.sin(angle), 1 - np.cos(angle)
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


@dataclass(frozen=True)
class HandShape:
    """One operator's hand: scale and per-bone lengths (metres), radii and skin colour."""

    base: dict[str, np.ndarray]
    bones: dict[str, np.ndarray]
    radii: dict[str, float]
    skin: tuple[float, float, float]
    forearm_radius: float

    @classmethod
    def sample(cls, rng: np.random.Generator) -> HandShape:
        """An adult hand: overall scale 0.9..1.1, each bone +-4%, one of several skin tones."""
        scale = rng.uniform(0.9, 1.1)
        base = {f: np.array(v) * scale * rng.uniform(0.97, 1.03, 3) for f, v in _BASE.items()}
        bones = {f: np.array(v) * scale * rng.uniform(0.96, 1.04, 3) for f, v in _BONES.items()}
        radii = {f: r * scale * rng.uniform(0.95, 1.05) for f, r in _RADII.items()}
        tones = [(0.80, 0.55, 0.42), (0.70, 0.46, 0.33), (0.55, 0.34, 0.22), (0.86, 0.64, 0.52), (0.42, 0.26, 0.17)]
        skin = tones[rng.integers(len(tones))]
        return cls(base, bones, radii, tuple(float(c) for c in skin), 0.027 * scale)

    @property
    def size_m(self) -> float:
        """Wrist to middle fingertip with the hand flat, metres."""
        return float(np.linalg.norm(self.base["middle"]) + self.bones["middle"].sum())


def finger_flexion(grip: float, style: float = 0.0) -> dict[str, np.ndarray]:
    """Joint flexion angles (rad) per finger for a grip value 0 (open) .. 1 (closed on a part).

    ``style`` in -1..1 varies the resting curl between operators.
    """
    rest = 0.18 + 0.08 * style
    g = float(np.clip(grip, 0.0, 1.0))
    out = {}
    for f, (m, p, d) in {"index": (0.75, 0.95, 0.55), "middle": (0.85, 1.05, 0.6), "ring": (0.95, 1.1, 0.6), "little": (1.05, 1.15, 0.6)}.items():
        out[f] = np.array([rest + g * m, rest * 1.3 + g * p, rest + g * d])
    out["thumb"] = np.array([0.15 + 0.35 * g, 0.12 + 0.35 * g, 0.1 + 0.4 * g])
    return out


def hand_joints_local(shape: HandShape, grip: float, style: float = 0.0) -> np.ndarray:
    """``(21, 3)`` joint positions in the hand frame, metres."""
    flex = finger_flexion(grip, style)
    joints = np.zeros((21, 3))
    z = np.array([0.0, 0.0, 1.0])
    for f, idx in FINGERS.items():
        p = shape.base[f].copy()
        joints[idx[0]] = p
        if f == "thumb":
            # the thumb points out and forward, pronated towards the palm
            direction = _rot(z, -0.75) @ np.array([0.0, 1.0, 0.0])
            direction = _rot([0.0, 1.0, 0.0], 0.5) @ direction
            bend_axis = np.cross(direction, _rot([0.0, 1.0, 0.0], -0.9) @ np.array([1.0, 0.0, 0.0]))
            bend_axis /= np.linalg.norm(bend_axis)
            opposition = 0.55 * np.clip(grip, 0, 1)
            direction = _rot(z, opposition) @ direction
            bend_axis = _rot(z, opposition) @ bend_axis
        else:
            direction = _rot(z, _SPLAY[f] * (1 - 0.6 * np.clip(grip, 0, 1))) @ (p / np.linalg.norm(p) * 0.3 + np.array([0.0, 0.7, 0.0]))
            direction /= np.linalg.norm(direction)
            bend_axis = np.cross(direction, z)
            bend_axis /= np.linalg.norm(bend_axis)  # y x z = x: rotating +y towards +z
        angle = 0.0
        for j, length in enumerate(shape.bones[f]):
            angle += flex[f][j]
            d = _rot(bend_axis, angle) @ direction
            p = p + length * d
            joints[idx[j + 1]] = p
    return joints


def hand_primitives(shape: HandShape, joints_world: np.ndarray, rotation: np.ndarray, shoulder_world: np.ndarray) -> list:
    """Solid primitives of the hand (and forearm) for joints ``(21, 3)`` in the world frame.

    ``rotation`` is the hand frame's world rotation (columns x, y, z of the hand frame).
    """
    skin = Material(shape.skin, HAND_ID, specular=0.06, texture="skin")
    sleeve = Material((0.12, 0.16, 0.28), FOREARM_ID, specular=0.02)
    prims: list = []
    for f, idx in FINGERS.items():
        r = shape.radii[f]
        chain = [0, *idx] if f == "thumb" else list(idx)
        pairs = list(itertools.pairwise(chain))
        radii = [r * (1.25 if f == "thumb" and k == 0 else 1.0 - 0.08 * k) for k in range(len(pairs))]
        prims.append(Capsules(joints_world[[i for i, _ in pairs]], joints_world[[j for _, j in pairs]], np.array(radii), skin))
    wrist = joints_world[0]
    # the palm: rounded, a fan of capsules from the two sides of the wrist to the knuckles, the knuckles
    # joined, and a second fan across the middle of the palm (no flat faces or sharp edges)
    k = shape.radii["middle"] / _RADII["middle"]  # the operator's hand size
    side = rotation[:, 0] * 0.016 * k
    radial, ulnar = wrist + side, wrist - side
    knuckles = joints_world[[5, 9, 13, 17]]
    mid = 0.55 * knuckles + 0.45 * np.stack([radial, radial, ulnar, ulnar])
    starts = np.concatenate([np.stack([radial, radial, ulnar, ulnar, radial]), knuckles[:3], mid[:3], mid])
    ends = np.concatenate([np.stack([joints_world[5], joints_world[9], joints_world[13], joints_world[17], ulnar]), knuckles[1:], mid[1:], knuckles])
    prims.append(Capsules(starts, ends, _PALM_RADII * k, skin))
    # forearm towards the operator's shoulder, with a sleeve from mid-forearm
    arm = shoulder_world - wrist
    arm /= np.linalg.norm(arm)
    elbow = wrist + 0.26 * arm
    mid = wrist + 0.07 * arm
    prims.append(Capsules.one(wrist + 0.01 * arm, mid, shape.forearm_radius * 0.85, skin))
    prims.append(Capsules.one(mid, elbow, shape.forearm_radius * 1.15, sleeve))
    return prims
