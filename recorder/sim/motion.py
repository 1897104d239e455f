"""Operator motion: each action as minimum-jerk hand movements, grasps and releases over time.

An action is a list of :class:`Segment` s (reach, grasp, carry, join, release, retract, idle).
Each moves the *grip point* (between thumb and fingertips) from one position to another with a
minimum-jerk time course, lifted along an arc, while the hand's yaw, pitch, twist and grip change
with the same course. Events at segment ends attach a part to the hand or put it down. A
:class:`Timeline` evaluates the whole session at any time: hand pose, 21 joints, where every part
is, the stage and the action in progress.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from recorder.config import Procedure
from recorder.sim.hand import HandShape, hand_joints_local
from recorder.sim.scene import UP, Pose, Station, rot_z

DEVIATIONS = ("none", "skip-stage", "swap-order", "wrong-motion", "incomplete", "rework")

_Y0 = np.array([0.0, -1.0, 0.0])  # hand forward at yaw 0: away from the operator
_R0 = np.column_stack([np.cross(_Y0, [0.0, 0.0, 1.0]), _Y0, [0.0, 0.0, 1.0]])  # palm down


def min_jerk(tau: np.ndarray | float) -> np.ndarray | float:
    """Minimum-jerk position profile 10 t^3 - 15 t^4 + 6 t^5 on t in [0, 1]."""
    t = np.clip(tau, 0.0, 1.0)
    return t * t * t * (10 - 15 * t + 6 * t * t)


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def hand_rotation(yaw: float, pitch: float, twist: float) -> np.ndarray:
    """World rotation of the hand frame: palm down, fingers forward at ``yaw`` (about the vertical),
    tipped down by ``pitch``, then twisted by ``twist`` about the vertical."""
    return rot_z(twist) @ rot_z(yaw) @ _R0 @ _rx(pitch)


@dataclass(frozen=True)
class OperatorStyle:
    """How one simulated operator moves (drawn from the operator number)."""

    operator: int
    shape: HandShape
    speed: float
    arc_m: float
    lateral_m: float
    pitch_grasp: float
    curl: float
    tremor_m: float
    shoulder: np.ndarray
    rest: np.ndarray

    @classmethod
    def sample(cls, operator: int) -> OperatorStyle:
        rng = np.random.default_rng([7919, operator])
        return cls(
            operator=operator,
            shape=HandShape.sample(rng),
            speed=float(rng.uniform(0.85, 1.2)),
            arc_m=float(rng.uniform(0.035, 0.06)),
            lateral_m=float(rng.uniform(-0.03, 0.03)),
            pitch_grasp=float(rng.uniform(0.55, 0.8)),
            curl=float(rng.uniform(-1, 1)),
            tremor_m=float(rng.uniform(0.0003, 0.0008)),
            shoulder=np.array([rng.uniform(0.10, 0.2), rng.uniform(0.42, 0.5), rng.uniform(0.64, 0.68)]),
            rest=np.array([rng.uniform(0.02, 0.08), rng.uniform(0.12, 0.16), rng.uniform(0.69, 0.72)]),
        )


@dataclass(frozen=True)
class Segment:
    """One movement of the grip point, with its events.

    ``attach``/``release`` name a part index (0-based action index) and where it goes:
    ``release_to`` is ``"assembled"`` or ``"bin"``.
    """

    phase: str
    duration: float
    p0: np.ndarray
    p1: np.ndarray
    yaw: tuple[float, float]
    pitch: tuple[float, float]
    grip: tuple[float, float]
    arc_m: float = 0.0
    lateral_m: float = 0.0
    twist_cycles: float = 0.0
    twist_rad: float = 0.0
    wobble_m: float = 0.0
    attach: int | None = None
    detach_from_assembly: bool = False
    release: int | None = None
    release_to: str = "assembled"
    action: int = 0  # 1-based action id in progress (0: none)
    kind: str = "assemble"


@dataclass
class Timeline:
    """The whole simulated session: segments laid end to end from time 0 (seconds)."""

    station: Station
    style: OperatorStyle
    segments: list[Segment]
    grip_local: np.ndarray
    deviations: list[dict] = field(default_factory=list)
    starts: np.ndarray = field(init=False)
    tremor: np.ndarray = field(init=False)
    events: list = field(init=False)

    def __post_init__(self) -> None:
        self.starts = np.concatenate([[0.0], np.cumsum([s.duration for s in self.segments])])
        rng = np.random.default_rng([31, self.style.operator])
        # per axis: 3 tremor sinusoids (8-12 Hz) and 2 slow drifts (0.2-0.7 Hz): (axis, k, [freq, phase, amp])
        fast = np.stack([rng.uniform(8, 12, (3, 3)), rng.uniform(0, 2 * np.pi, (3, 3)), np.full((3, 3), self.style.tremor_m / 2)], -1)
        slow = np.stack([rng.uniform(0.2, 0.7, (3, 2)), rng.uniform(0, 2 * np.pi, (3, 2)), np.full((3, 2), 0.0015)], -1)
        self.tremor = np.concatenate([fast, slow], axis=1)
        self.events = self._events()

    @property
    def duration(self) -> float:
        return float(self.starts[-1])

    def _segment_at(self, t: float) -> tuple[int, float]:
        i = int(np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.segments) - 1))
        seg = self.segments[i]
        return i, float(np.clip((t - self.starts[i]) / seg.duration, 0.0, 1.0))

    def hand(self, t: float) -> tuple[Pose, float, np.ndarray]:
        """Hand pose (world from hand frame), grip value and ``(21, 3)`` world joints at time ``t`` s."""
        i, tau = self._segment_at(t)
        seg = self.segments[i]
        s = float(min_jerk(tau))
        p = seg.p0 + (seg.p1 - seg.p0) * s + UP * seg.arc_m * np.sin(np.pi * s)
        horiz = seg.p1 - seg.p0
        horiz[2] = 0.0
        if np.linalg.norm(horiz) > 1e-6 and seg.lateral_m:
            side = np.cross(horiz / np.linalg.norm(horiz), UP)
            p = p + side * seg.lateral_m * np.sin(np.pi * s)
        if seg.wobble_m:
            p = p + np.array([1.0, 0.0, 0.0]) * seg.wobble_m * np.sin(6 * np.pi * tau)
        trem = self.tremor
        p = p + np.sum(trem[..., 2] * np.sin(2 * np.pi * trem[..., 0] * t + trem[..., 1]), axis=1)
        yaw = seg.yaw[0] + (seg.yaw[1] - seg.yaw[0]) * s
        pitch = seg.pitch[0] + (seg.pitch[1] - seg.pitch[0]) * s
        twist = seg.twist_rad * np.sin(2 * np.pi * seg.twist_cycles * tau) if seg.twist_cycles else 0.0
        grip = seg.grip[0] + (seg.grip[1] - seg.grip[0]) * float(min_jerk(tau))
        R = hand_rotation(yaw, pitch, twist)
        wrist = p - R @ self.grip_local
        joints = hand_joints_local(self.style.shape, grip, self.style.curl) @ R.T + wrist
        return Pose(R, wrist), grip, joints

    def _events(self) -> list[tuple[float, int, str, Pose | None]]:
        """Part events in time order: (time, part, "attach" | "bin" | "assembled", pose in hand)."""
        out = []
        for i, seg in enumerate(self.segments):
            if seg.attach is not None:
                end = float(self.starts[i + 1])
                hand_pose = self.hand(end - 1e-9)[0]
                origin = self.station.part_pose_assembled(seg.attach) if seg.detach_from_assembly else self.station.bin_poses[seg.attach]
                out.append((end, seg.attach, "attach", hand_pose.inverse().compose(origin)))
            if seg.release is not None:
                out.append((float(self.starts[i]), seg.release, seg.release_to, None))
        return sorted(out, key=lambda e: e[0])

    def parts(self, t: float) -> tuple[list[str], list[Pose]]:
        """Where each part is at time ``t`` ("bin", "hand", "assembled") and its world pose."""
        n = len(self.station.parts)
        where = ["bin"] * n
        in_hand: dict[int, Pose] = {}
        for when, k, what, offset in self.events:
            if when > t:
                break
            if what == "attach" and offset is not None:
                where[k] = "hand"
                in_hand[k] = offset
            else:
                where[k] = what
                in_hand.pop(k, None)
        hand_pose = self.hand(t)[0] if in_hand else None
        poses = []
        for k in range(n):
            if where[k] == "hand" and hand_pose is not None:
                poses.append(hand_pose.compose(in_hand[k]))
            elif where[k] == "assembled":
                poses.append(self.station.part_pose_assembled(k))
            else:
                poses.append(self.station.bin_poses[k])
        return where, poses

    def action_at(self, t: float) -> tuple[int, str]:
        """The action id (0 = none) and phase at time ``t``."""
        i, _ = self._segment_at(t)
        return self.segments[i].action, self.segments[i].phase


def stage_of(assembled: np.ndarray) -> int:
    """The stage shown by the assembled parts: 1 + the number of leading parts in place."""
    m = 0
    while m < len(assembled) and assembled[m]:
        m += 1
    return m + 1


def _yaw_towards(style: OperatorStyle, target: np.ndarray) -> float:
    d = target - style.shoulder
    return float(np.arctan2(d[0], -d[1]))


def _action_segments(
    station: Station, style: OperatorStyle, k: int, action_id: int, motion: str, rng: np.random.Generator, start: np.ndarray, *, remove: bool = False
) -> list[Segment]:
    """Segments of one action: take part ``k`` from its bin to the fixture (or back, if ``remove``)."""
    v = lambda: float(rng.uniform(0.92, 1.08)) / style.speed  # noqa: E731 - per-session timing variation
    bin_p = station.bin_poses[k].t
    asm_p = station.part_pose_assembled(k).t
    src, dst = (asm_p, bin_p) if remove else (bin_p, asm_p)
    hover = UP * 0.035
    y_src, y_dst, y_rest = _yaw_towards(style, src), _yaw_towards(style, dst), _yaw_towards(style, style.rest + _Y0 * 0.2)
    pg = style.pitch_grasp
    carry_pitch = pg * 0.8
    join_pitch = pg + (0.45 if motion == "screw" else 0.1)
    common = {"action": action_id, "kind": "remove" if remove else "assemble"}
    lat = style.lateral_m + float(rng.normal(0, 0.006))
    segs = [
        Segment("reach", 1.0 * v(), start, src + hover, (y_rest, y_src), (0.3, pg), (0.15, 0.0), style.arc_m, lat, **common),
        Segment("grasp", 0.45 * v(), src + hover, src, (y_src, y_src), (pg, pg), (0.0, 1.0), attach=k, detach_from_assembly=remove, **common),
        Segment("carry", 1.1 * v(), src, dst + hover * 1.4, (y_src, y_dst), (pg, carry_pitch), (1.0, 1.0), style.arc_m * 1.2, -lat, **common),
    ]
    if remove or motion == "place":
        segs.append(Segment("place", 0.45 * v(), dst + hover * 1.4, dst, (y_dst, y_dst), (carry_pitch, pg), (1.0, 1.0), **common))
    elif motion == "insert":
        segs.append(Segment("insert", 0.75 * v(), dst + hover * 1.4, dst, (y_dst, y_dst), (carry_pitch, pg), (1.0, 1.0), wobble_m=0.0015, **common))
    elif motion == "screw":
        segs.append(Segment("approach", 0.35 * v(), dst + hover * 1.4, dst + UP * 0.004, (y_dst, y_dst), (carry_pitch, join_pitch), (1.0, 1.0), **common))
        segs.append(
            Segment("screw", 1.6 * v(), dst + UP * 0.004, dst, (y_dst, y_dst), (join_pitch, join_pitch), (1.0, 1.0), twist_cycles=3, twist_rad=0.8, **common)
        )
    elif motion == "wrong":
        # a looping detour and a twist where none belongs
        mid = dst + hover * 1.4 + np.array([0.0, 0.12, -0.06])
        segs.append(Segment("detour", 0.8 * v(), dst + hover * 1.4, mid, (y_dst, y_dst + 0.9), (carry_pitch, 0.1), (1.0, 1.0), 0.05, 0.08, **common))
        segs.append(Segment("place", 0.9 * v(), mid, dst, (y_dst + 0.9, y_dst), (0.1, pg), (1.0, 1.0), twist_cycles=1.5, twist_rad=0.7, **common))
    else:
        raise ValueError(f"unknown motion {motion!r}")
    segs.append(
        Segment(
            "release",
            0.3 * v(),
            dst,
            dst + UP * 0.01,
            (y_dst, y_dst),
            (segs[-1].pitch[1], pg),
            (1.0, 0.1),
            release=k,
            release_to="bin" if remove else "assembled",
            **common,
        )
    )
    segs.append(Segment("retract", 0.9 * v(), dst + UP * 0.01, style.rest, (y_dst, y_rest), (pg, 0.3), (0.1, 0.15), style.arc_m * 0.8, lat * 0.5, **common))
    return segs


def _idle(style: OperatorStyle, duration: float) -> Segment:
    y = _yaw_towards(style, style.rest + _Y0 * 0.2)
    return Segment("idle", duration, style.rest, style.rest, (y, y), (0.3, 0.3), (0.15, 0.15))


def build_timeline(
    procedure: Procedure, station: Station, style: OperatorStyle, deviation: str, rng: np.random.Generator, duration_s: float | None = None
) -> Timeline:
    """Plan a whole session: the procedure's actions in order, with one deviation injected.

    Parameters
    ----------
    procedure, station, style
        What is assembled, where, and by whom.
    deviation
        One of :data:`DEVIATIONS`; which action it hits is drawn from ``rng``.
    rng
        Per-session randomness (timing variation, deviation choice).
    duration_s
        If given, the session lasts this long: idle time is added at the end, or the operator
        works faster (at most 2x); ``None`` keeps the operator's natural pace.
    """
    if deviation not in DEVIATIONS:
        raise ValueError(f"deviation must be one of {DEVIATIONS}, got {deviation!r}")
    n = len(procedure.actions)
    motions = [a.motion for a in procedure.actions]
    order = list(range(n))
    devs: list[dict] = []
    wrong: int | None = None
    rework: int | None = None
    if deviation == "skip-stage":
        k = int(rng.integers(1, n - 1))
        order.remove(k)
        devs.append(
            {
                "mode": deviation,
                "action": k + 1,
                "detail": f"action {k + 1} ({procedure.actions[k].name}) is never performed; its part stays in area {procedure.actions[k].area}",
            }
        )
    elif deviation == "swap-order":
        k = int(rng.integers(0, n - 1))
        order[k], order[k + 1] = order[k + 1], order[k]
        devs.append({"mode": deviation, "action": k + 1, "detail": f"actions {k + 1} and {k + 2} are performed in swapped order"})
    elif deviation == "wrong-motion":
        wrong = int(rng.integers(0, n))
        used = "place (no screwing twist)" if motions[wrong] == "screw" else "a looping detour with a twist"
        devs.append(
            {
                "mode": deviation,
                "action": wrong + 1,
                "detail": f"action {wrong + 1} ({procedure.actions[wrong].name}) is done as {used} instead of '{motions[wrong]}'",
            }
        )
    elif deviation == "rework":
        rework = int(rng.integers(1, n - 1))
        devs.append(
            {
                "mode": deviation,
                "action": rework + 1,
                "detail": f"after action {rework + 1} the part is taken out again and returned to its bin, then the action is redone",
            }
        )
    elif deviation == "incomplete":
        devs.append(
            {
                "mode": deviation,
                "action": n,
                "detail": f"the recording ends while action {n} ({procedure.actions[-1].name}) is carried, before the part is placed",
            }
        )

    hand_shape = style.shape
    grip_local = hand_joints_local(hand_shape, 1.0, style.curl)[[4, 8, 12]].mean(axis=0)
    segs: list[Segment] = [_idle(style, 0.6)]
    for k in order:
        motion = motions[k]
        if k == wrong:
            motion = "place" if motion == "screw" else "wrong"
        segs += _action_segments(station, style, k, k + 1, motion, rng, style.rest)
        if k == rework:
            segs += _action_segments(station, style, k, k + 1, "place", rng, style.rest, remove=True)
            segs += _action_segments(station, style, k, k + 1, motions[k], rng, style.rest)
        segs.append(_idle(style, float(rng.uniform(0.3, 0.6))))
    if deviation == "incomplete":
        # drop the last action's segments after half of its carry
        last = max(i for i, s in enumerate(segs) if s.phase == "carry")
        segs = [*segs[:last], replace(segs[last], duration=segs[last].duration * 0.5, p1=(segs[last].p0 + segs[last].p1) / 2)]
    timeline = Timeline(station, style, segs, grip_local, devs)
    if duration_s is not None:
        natural = timeline.duration
        if duration_s >= natural:
            if deviation != "incomplete":
                segs.append(_idle(style, duration_s - natural))
        elif duration_s >= natural / 2:
            f = duration_s / natural
            segs = [replace(s, duration=s.duration * f) for s in segs]
        else:
            raise ValueError(f"--duration {duration_s:g} s is too short: this procedure takes the operator about {natural:.1f} s (at most 2x faster)")
        timeline = Timeline(station, style, segs, grip_local, devs)
    return timeline


def idle_until(timeline: Timeline, duration_s: float) -> Timeline:
    """The same session with the operator resting at the end until ``duration_s`` (seconds); unchanged if it lasts that long already."""
    if timeline.duration >= duration_s:
        return timeline
    segs = [*timeline.segments, _idle(timeline.style, duration_s - timeline.duration)]
    return Timeline(timeline.station, timeline.style, segs, timeline.grip_local, timeline.deviations)


def action_windows(timeline: Timeline, lead_s: float, lag_s: float) -> list[tuple[int, str, float, float]]:
    """Each executed action as ``(action id, kind, start s, end s)``: from ``lead_s`` before its grasp
    to ``lag_s`` after its release starts, as the analysis cuts actions (from the hand entering the
    part's work area, until the stage change the placed part shows is confirmed). Repeated actions
    (rework) give one window per execution."""
    out = []
    for i, seg in enumerate(timeline.segments):
        if seg.phase != "grasp":
            continue
        j = next((k for k in range(i, len(timeline.segments)) if timeline.segments[k].phase == "release"), None)
        if j is None:  # incomplete: never released
            continue
        start = max(0.0, float(timeline.starts[i]) - lead_s)
        end = min(timeline.duration, float(timeline.starts[j]) + lag_s)
        out.append((seg.action, seg.kind, start, end))
    return out


def hand_joints(timeline: Timeline, times_s: np.ndarray) -> np.ndarray:
    """``(T, 21, 3)`` true world joints (metres) at ``times_s``."""
    return np.stack([timeline.hand(float(t))[2] for t in times_s])
