"""The simulated station: table, fixture, part bins and the six-stage workpiece.

Positions come from the procedure (areas, fixture; world frame, metres). Stage 1 is the bare base
plate in the fixture; each action adds one part, each of its own shape and colour:
a red L-bracket, a grey upright shaft, a blue gear on the shaft, a yellow cover plate on the
bracket and a small black screw in the cover.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recorder.config import Procedure, WorkArea
from recorder.sim.raycast import Box, Cylinder, Lighting, Material

TABLE_ID, FLOOR_ID, FIXTURE_ID, BASE_ID = 1, 2, 3, 20
BIN_ID0 = 10  # + area id
PART_ID0 = 20  # + action id (stage 1's base plate is 20)

UP = np.array([0.0, 0.0, -1.0])  # world z points down (away from the overhead Kinect)


def rot_z(angle: float) -> np.ndarray:
    """Rotation about the world vertical."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# The table top's linear RGB albedo: an ESD mat (matte blue-grey), as assembly stations usually
# have. On a wood-coloured top MediaPipe's palm detector finds the skin-toned hand far less often.
TABLE_COLOUR = (0.22, 0.30, 0.36)


@dataclass(frozen=True)
class Pose:
    """Rigid pose in the world: rotation (3, 3) and translation (3,) m."""

    R: np.ndarray
    t: np.ndarray

    def apply(self, p: np.ndarray) -> np.ndarray:
        return self.R @ p + self.t

    def compose(self, other: Pose) -> Pose:
        """``self @ other``."""
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def inverse(self) -> Pose:
        return Pose(self.R.T, -self.R.T @ self.t)


@dataclass(frozen=True)
class PartShape:
    """A part as primitives in its own frame (origin at the part's grasp point, z down).

    ``height_m`` is its extent along the vertical; ``seat`` its pose on the base plate frame when
    assembled; ``small`` marks parts grasped with a pinch.
    """

    name: str
    kind: str
    colour: tuple[float, float, float]
    height_m: float
    seat: Pose
    small: bool


def _part_prims(part: PartShape, pose: Pose, obj_id: int) -> list:
    m = Material(part.colour, obj_id, specular=0.25 if part.kind in ("shaft", "screw") else 0.08)
    R, t = pose.R, pose.t
    z = R[:, 2]  # part "down"
    if part.kind == "bracket":
        return [
            Box(pose.apply(np.array([0.0, 0.0, 0.018])), R, np.array([0.030, 0.016, 0.004]), m),
            Box(pose.apply(np.array([-0.026, 0.0, 0.0])), R, np.array([0.004, 0.016, 0.022]), m),
        ]
    if part.kind == "shaft":
        return [Cylinder(t - z * 0.030, t + z * 0.030, 0.0065, m)]
    if part.kind == "gear":
        prims = [Cylinder(t - z * 0.006, t + z * 0.006, 0.019, m)]
        for k in range(10):
            a = 2 * np.pi * k / 10
            c = pose.apply(np.array([0.021 * np.cos(a), 0.021 * np.sin(a), 0.0]))
            prims.append(Box(c, R @ rot_z(a), np.array([0.004, 0.0025, 0.006]), m))
        prims.append(Cylinder(t - z * 0.0065, t + z * 0.0065, 0.0068, Material((0.15, 0.15, 0.18), obj_id)))
        return prims
    if part.kind == "cover":
        return [Box(t, R, np.array([0.024, 0.018, 0.003]), m)]
    if part.kind == "screw":
        return [Cylinder(t - z * 0.0065, t - z * 0.0040, 0.0052, m), Cylinder(t - z * 0.0040, t + z * 0.008, 0.0024, m)]
    raise ValueError(f"unknown part kind {part.kind!r}")


@dataclass(frozen=True)
class Station:
    """The static geometry and appearance of one simulated station."""

    table_top_z: float
    fixture: WorkArea
    areas: tuple[WorkArea, ...]
    base_pose: Pose
    parts: tuple[PartShape, ...]  # one per action, in action order
    bin_poses: tuple[Pose, ...]  # where each part waits, in action order
    lighting: Lighting
    table_colour: tuple[float, float, float]
    bin_colours: tuple[tuple[float, float, float], ...]

    @classmethod
    def build(cls, procedure: Procedure, rng: np.random.Generator) -> Station:
        """The station of a procedure, with colours, lighting and small pose jitter drawn from ``rng``."""
        if procedure.fixture is None:
            raise ValueError("the simulator needs a [fixture] in the procedure")
        fixture = procedure.fixture
        table_top = float(max(a.center_m[2] + a.size_m[2] / 2 for a in (*procedure.areas, fixture)))
        jitter = lambda s: rng.normal(0, s)  # noqa: E731
        base_top = fixture.center_m[2] - fixture.size_m[2] / 2 - 0.012
        base_pose = Pose(rot_z(jitter(0.02)), np.array([fixture.center_m[0] + jitter(0.002), fixture.center_m[1] + jitter(0.002), base_top]))
        kinds = ["bracket", "shaft", "gear", "cover", "screw"]
        colours = {
            "bracket": (0.75, 0.10, 0.08),
            "shaft": (0.62, 0.63, 0.66),
            "gear": (0.10, 0.25, 0.75),
            "cover": (0.90, 0.75, 0.10),
            "screw": (0.05, 0.05, 0.05),
        }
        heights = {"bracket": 0.044, "shaft": 0.060, "gear": 0.012, "cover": 0.006, "screw": 0.015}
        # seats in the base-plate frame (z down: negative z is above the plate top)
        seats = {
            "bracket": Pose(np.eye(3), np.array([-0.030, 0.0, -0.022])),
            "shaft": Pose(np.eye(3), np.array([0.032, 0.0, -0.030])),
            "gear": Pose(np.eye(3), np.array([0.032, 0.0, -0.018])),
            "cover": Pose(np.eye(3), np.array([-0.050, 0.0, -0.047])),
            "screw": Pose(np.eye(3), np.array([-0.050, 0.0, -0.056])),
        }
        n_actions = len(procedure.actions)
        parts = []
        for k in range(n_actions):
            kind = kinds[k % len(kinds)]
            shade = np.clip(np.array(colours[kind]) * rng.uniform(0.9, 1.1, 3), 0, 1)
            parts.append(PartShape(kind, kind, tuple(float(c) for c in shade), heights[kind], seats[kind], kind in ("screw", "shaft", "cover")))
        bin_poses = []
        for action, part in zip(procedure.actions, parts):
            area = procedure.area(action.area)
            top = area.center_m[2] - area.size_m[2] / 2
            lie = np.array([area.center_m[0] + jitter(0.004), area.center_m[1] + jitter(0.004), top - part.height_m / 2 - 0.001])
            bin_poses.append(Pose(rot_z(jitter(0.15)), lie))
        light = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.2, 0.5), -1.0])
        light /= np.linalg.norm(light)
        lighting = Lighting(light, ambient=rng.uniform(0.28, 0.4), key=rng.uniform(0.65, 0.85), background=tuple(rng.uniform(0.25, 0.4, 3).round(3)))
        table = tuple(float(c) for c in np.array(TABLE_COLOUR) * rng.uniform(0.85, 1.15, 3))
        bins = tuple(tuple(float(c) for c in rng.uniform(0.15, 0.45, 3)) for _ in procedure.areas)
        return cls(table_top, fixture, tuple(procedure.areas), base_pose, tuple(parts), tuple(bin_poses), lighting, table, bins)

    def part_pose_assembled(self, k: int) -> Pose:
        """World pose of part ``k`` (0-based action index) once assembled."""
        return self.base_pose.compose(self.parts[k].seat)

    def static_primitives(self) -> list:
        """Table, floor, fixture, bins and the base plate."""
        prims = [
            Box(
                np.array([0.0, 0.0, self.table_top_z + 0.02]),
                np.eye(3),
                np.array([0.75, 0.5, 0.02]),
                Material(self.table_colour, TABLE_ID, 0.03),
            ),
            Box(np.array([0.0, 0.0, 1.62]), np.eye(3), np.array([3.0, 3.0, 0.02]), Material((0.22, 0.22, 0.24), FLOOR_ID, 0.0)),
        ]
        f = self.fixture
        prims.append(Box(np.array(f.center_m), np.eye(3), np.array(f.size_m) / 2, Material((0.18, 0.18, 0.2), FIXTURE_ID, 0.1)))
        for area, colour in zip(self.areas, self.bin_colours):
            c, s = np.array(area.center_m), np.array(area.size_m) / 2
            m = Material(colour, BIN_ID0 + area.id, 0.05)
            wall = 0.004
            prims.append(Box(c + np.array([0, 0, s[2] - 0.004]), np.eye(3), np.array([s[0], s[1], 0.004]), m))
            for sx, sy, hx, hy in ((1, 0, wall, s[1]), (-1, 0, wall, s[1]), (0, 1, s[0], wall), (0, -1, s[0], wall)):
                prims.append(Box(c + np.array([sx * (s[0] - wall), sy * (s[1] - wall), 0.0]), np.eye(3), np.array([hx, hy, s[2]]), m))
        prims.append(
            Box(self.base_pose.t + np.array([0, 0, 0.006]), self.base_pose.R, np.array([0.075, 0.045, 0.006]), Material((0.55, 0.57, 0.6), BASE_ID, 0.2))
        )
        return prims

    def part_primitives(self, k: int, pose: Pose) -> list:
        """Primitives of part ``k`` at a world pose."""
        return _part_prims(self.parts[k], pose, PART_ID0 + k + 1)

    def workpiece_corners(self, present: np.ndarray) -> np.ndarray:
        """``(M, 3)`` world points bounding the workpiece (base plate + assembled parts present)."""
        pts = []
        hx, hy = 0.075, 0.045
        for sx in (-1, 1):
            for sy in (-1, 1):
                for dz in (0.0, 0.012):
                    pts.append(self.base_pose.apply(np.array([sx * hx, sy * hy, dz])))
        for k, on in enumerate(present):
            if on:
                pose = self.part_pose_assembled(k)
                h = self.parts[k].height_m / 2 + 0.005
                for sx in (-1, 1):
                    for sy in (-1, 1):
                        for sz in (-1, 1):
                            pts.append(pose.apply(np.array([sx * 0.03, sy * 0.025, sz * h])))
        return np.array(pts)
