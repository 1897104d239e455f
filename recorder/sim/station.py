"""Simulate a whole station session: render every stream, write a real SESSION plus ground truth.

Per stream, capture times follow the configured rate with jitter (and optional drops); the Kinect
also gets a device clock that drifts. Every frame is rendered at its own capture time from the
:class:`~recorder.sim.motion.Timeline`. Colour gets optical blur and sensor noise; the Kinect depth
(uint16 mm) is rendered in the rig's Kinect depth camera (its own intrinsics, 640x576 at full
scale, and its pose, tilted and offset from the colour camera as the device's are) and gets the
sensor's noise model: sigma = 1.5 mm + 0.1% of the distance, invalid pixels at depth edges and in
the projector's shadow beside them, dropouts on black parts, and nothing outside the 0.5-3.86 m
range. The guidance's prompts go to ``events.jsonl`` as the simulated operator moves them on
(:mod:`recorder.sim.guided`), and the stage labels derived from them to
``stage_labels.derived.csv`` (:mod:`recorder.guided_labels`). ``registered_depth`` renders it in the colour camera instead and writes a schema-1 session,
as the recorder did before depth had a camera of its own (for tests and comparisons).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from recorder.config import Procedure, load_procedure
from recorder.errors import AsmcheckError
from recorder.guidance import ASSEMBLY_COMPLETE
from recorder.guided_labels import write_derived_labels
from recorder.projection import project
from recorder.record_options import STOP_DELAY_S
from recorder.rig import Camera, Rig, default_rig, scaled_rig
from recorder.session import SESSION_SCHEMA_VERSION, default_streams, ensure_new_session_dir
from recorder.session_writer import SessionWriter
from recorder.sim.guided import guided_prompts
from recorder.sim.hand import hand_primitives
from recorder.sim.motion import DEVIATIONS, OperatorStyle, Timeline, build_timeline, idle_until, stage_of
from recorder.sim.raycast import F32, Layer, ViewRenderer
from recorder.sim.scene import Station
from recorder.sim.truth import ARRAYS, array_path, truth_dir, truth_path

logger = logging.getLogger(__name__)

TRUTH_SCHEMA_VERSION = 1
DEPTH_RANGE_M = (0.5, 3.86)  # Azure Kinect NFOV unbinned
NS = 1_000_000_000


@dataclass(frozen=True)
class SimOptions:
    """Settings of one simulated session (``asmcheck simulate``)."""

    seed: int = 0
    scale: float = 1.0
    operator: int = 0
    deviation: str = "none"
    duration_s: float | None = None
    fps: float = 30.0
    drop_rate: float = 0.0
    kinect_drift_ppm: float = 80.0
    segment_s: float = 1.0
    registered_depth: bool = False

    def __post_init__(self) -> None:
        if self.deviation not in DEVIATIONS:
            raise AsmcheckError(None, f"--deviation {self.deviation!r}: expected one of {', '.join(DEVIATIONS)}")
        if not 0.05 <= self.scale <= 1.0:
            raise AsmcheckError(None, f"--scale {self.scale:g}: expected a factor in 0.05..1")
        if not 0.0 <= self.drop_rate < 0.5:
            raise AsmcheckError(None, f"--drop-rate {self.drop_rate:g}: expected 0 <= rate < 0.5")
        if self.duration_s is not None and self.duration_s <= 0:
            raise AsmcheckError(None, f"--duration {self.duration_s:g}: expected a positive number of seconds")


@dataclass
class RenderedView:
    """One rendered frame of one camera, with its truth."""

    layer: Layer
    joints3d: np.ndarray  # (21, 3) world metres
    joints2d: np.ndarray  # (21, 2) px
    visible: np.ndarray  # (21,) bool: in the image and not hidden by a non-hand object
    bbox: np.ndarray  # (4,) x0, y0, x1, y1 px of the workpiece; NaN if off-screen
    stage: int
    parts_mask: int
    action: int


@dataclass
class StationRenderer:
    """Renders the simulated station at any time, for every camera of a rig."""

    rig: Rig
    station: Station
    timeline: Timeline
    views: dict[str, ViewRenderer] = field(init=False)
    _static: dict[str, tuple[tuple, Layer]] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        self.views = {cam.name: ViewRenderer(cam) for cam in self.rig}
        self.views.update({cam.depth.name: ViewRenderer(cam.depth) for cam in self.rig if cam.depth is not None})

    def _static_layer(self, name: str, where: list[str], poses: list) -> Layer:
        key = tuple(w if w != "hand" else "-" for w in where)
        cached = self._static.get(name)
        if cached is not None and cached[0] == key:
            return cached[1]
        view = self.views[name]
        prims = self.station.static_primitives()
        for k, w in enumerate(where):
            if w != "hand":
                prims += self.station.part_primitives(k, poses[k])
        layer = view.empty(self.station.lighting)
        view.draw(layer, prims, self.station.lighting)
        self._static[name] = (key, layer)
        return layer

    def render_depth(self, name: str, t_s: float) -> Layer:
        """The distances and object ids of view ``name`` (a depth camera) at session time ``t_s``, unshaded."""
        view = self.views[name]
        where, poses = self.timeline.parts(t_s)
        layer = self._static_layer(name, where, poses).copy()
        hand_pose, _, joints = self.timeline.hand(t_s)
        prims = [p for k, w in enumerate(where) if w == "hand" for p in self.station.part_primitives(k, poses[k])]
        prims += hand_primitives(self.timeline.style.shape, joints, hand_pose.R, self.timeline.style.shoulder)
        view.draw(layer, prims, self.station.lighting, shaded=False)
        return layer

    def render(self, name: str, t_s: float) -> RenderedView:
        """Render camera ``name`` (a rig camera or a depth camera's name) at session time ``t_s`` seconds (noise-free)."""
        view = self.views[name]
        cam = view.camera
        lighting = self.station.lighting
        where, poses = self.timeline.parts(t_s)
        layer = self._static_layer(name, where, poses).copy()
        view.draw(layer, [p for k, w in enumerate(where) if w == "hand" for p in self.station.part_primitives(k, poses[k])], lighting)
        hand_pose, _, joints = self.timeline.hand(t_s)
        px = project(cam, joints)
        inside = np.all(np.isfinite(px), axis=1) & (px[:, 0] >= 0) & (px[:, 0] <= cam.width - 1) & (px[:, 1] >= 0) & (px[:, 1] <= cam.height - 1)
        visible = np.zeros(21, bool)
        if inside.any():
            u = np.rint(px[inside, 0]).astype(int)
            v = np.rint(px[inside, 1]).astype(int)
            dist = np.linalg.norm(joints[inside] - view.origin, axis=1)
            visible[inside] = layer.t[v, u] > dist - 0.010
        view.draw(layer, hand_primitives(self.timeline.style.shape, joints, hand_pose.R, self.timeline.style.shoulder), lighting)
        assembled = np.array([w == "assembled" for w in where])
        corners = project(cam, self.station.workpiece_corners(assembled))
        bbox = np.array([corners[:, 0].min(), corners[:, 1].min(), corners[:, 0].max(), corners[:, 1].max()])
        bbox = np.clip(bbox, [0, 0, 0, 0], [cam.width - 1, cam.height - 1, cam.width - 1, cam.height - 1])
        if not np.all(np.isfinite(bbox)) or bbox[2] - bbox[0] < 1 or bbox[3] - bbox[1] < 1:
            bbox = np.full(4, np.nan)
        action, _ = self.timeline.action_at(t_s)
        mask = int(sum(1 << k for k, on in enumerate(assembled) if on))
        return RenderedView(layer, joints, px, visible, bbox, stage_of(assembled), mask, action)


def depth_mm_clean(view: ViewRenderer, layer: Layer) -> np.ndarray:
    """Noise-free z depth (mm, float32) of a rendered Kinect layer; NaN where nothing was hit."""
    z = layer.t * view.zfac
    return np.where(np.isfinite(z), z * 1000.0, np.nan).astype(F32)


def depth_view(cam: Camera) -> str:
    """The view the depth of an ``rgbd`` camera is rendered in: its depth camera, else its own (registered)."""
    return cam.name if cam.depth is None else cam.depth.name


def without_depth_cameras(rig: Rig) -> Rig:
    """The rig as a schema-1 session knew it: no depth cameras (depth registered to the colour images)."""
    cams = tuple(Camera(c.name, c.kind, c.width, c.height, c.K, c.dist, c.R, c.t) for c in rig)
    return Rig(cams, rig.world_camera, rig.source, dict(rig.metadata))


def depth_sigma_mm(depth_mm: np.ndarray) -> np.ndarray:
    """Noise standard deviation of the simulated Kinect depth: 1.5 mm + 0.1% of the distance."""
    return 1.5 + 0.001 * depth_mm


def sensor_depth(view: ViewRenderer, layer: Layer, noise: np.ndarray, rng: np.random.Generator, scale: float, dark_ids: list[int]) -> np.ndarray:
    """The Kinect's uint16 depth (mm, 0 = invalid) for a rendered layer.

    ``noise`` is a standard-normal ``(H, W)`` field; ``dark_ids`` the object ids whose depth drops out
    (:meth:`~recorder.sim.scene.Station.dark_part_ids`).
    """
    clean = depth_mm_clean(view, layer)
    valid = np.isfinite(clean) & (clean >= DEPTH_RANGE_M[0] * 1000) & (clean <= DEPTH_RANGE_M[1] * 1000)
    z = np.where(np.isfinite(clean), clean, 0).astype(F32)
    kernel = np.ones((3, 3), np.uint8)
    zmax = cv2.dilate(z, kernel)
    zmin = cv2.erode(np.where(z > 0, z, F32(1e5)), kernel)
    edge = ((zmax - zmin) > 25.0).astype(np.uint8)
    w = max(1, round(5 * scale))
    shadow = cv2.dilate(edge, np.ones((1, 2 * w + 1), np.uint8), anchor=(2 * w, 0))  # extends to the left of edges
    valid &= ~(edge.astype(bool) | shadow.astype(bool))
    black = np.isin(layer.obj, dark_ids)  # dark parts absorb the IR
    if black.any():
        valid[black] &= rng.random(int(black.sum())) >= 0.6
    out = z + noise * depth_sigma_mm(z)
    return np.where(valid, np.clip(np.rint(out), 1, 65535), 0).astype(np.uint16)


def _noise_pair(rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Sensor noise N(0, sigma) in grey levels as two uint8 images to add and subtract (saturating)."""
    noise = np.rint(rng.normal(0.0, sigma, shape)).astype(np.int16)
    return np.clip(noise, 0, 255).astype(np.uint8), np.clip(-noise, 0, 255).astype(np.uint8)


def _capture_times(n: int, fps: float, start_ns: int, phase_ns: int, jitter_ns: float, rng: np.random.Generator) -> np.ndarray:
    t = start_ns + phase_ns + np.arange(n) * (NS / fps) + rng.normal(0.0, jitter_ns, n)
    t = np.rint(t).astype(np.int64)
    return np.maximum.accumulate(t + np.arange(n))  # strictly increasing


@dataclass
class SimResult:
    """What :func:`simulate_session` wrote."""

    path: Path
    frames: dict[str, int]
    duration_s: float
    truth: dict


@dataclass
class Simulation:
    """Everything a simulated session is made of, before anything is written."""

    options: SimOptions
    procedure: Procedure
    rig: Rig
    station: Station
    timeline: Timeline
    renderer: StationRenderer
    start_ns: int
    times: dict[str, np.ndarray]  # per camera: host capture times of the frames that are written
    phases: dict[str, int]
    device_offset_ns: int

    def session_time_s(self, host_time_ns: int) -> float:
        """Session time (s since the start) of a host timestamp."""
        return (host_time_ns - self.start_ns) / NS


def _prompts(procedure: Procedure, timeline: Timeline, seed: int) -> list[tuple[float, str, dict]]:
    """The guidance's prompts of the simulated recording (:func:`~recorder.sim.guided.guided_prompts`), the same for every call."""
    return guided_prompts(procedure, timeline, np.random.default_rng([seed, 9]))


def _stop_time_s(procedure: Procedure, timeline: Timeline, seed: int) -> float:
    """When the recorder would stop the simulated recording (s): :data:`~recorder.record_options.STOP_DELAY_S` after "Assembly complete",
    as a guided recording does (:class:`~recorder.record_options.RecordOptions`); the timeline's end where the guidance never completes."""
    done = [t for t, text, _ in _prompts(procedure, timeline, seed) if text == ASSEMBLY_COMPLETE]
    return done[0] + STOP_DELAY_S if done else timeline.duration


def build_simulation(options: SimOptions, procedure: Procedure | None = None, rig: Rig | None = None) -> Simulation:
    """Plan a simulated session (scene, operator, motion, capture times) from its options."""
    procedure = load_procedure() if procedure is None else procedure
    rig = scaled_rig(default_rig() if rig is None else rig, options.scale)
    if options.registered_depth:
        rig = without_depth_cameras(rig)
    station = Station.build(procedure, np.random.default_rng([options.seed, 2]))
    style = OperatorStyle.sample(options.operator)
    try:
        timeline = build_timeline(procedure, station, style, options.deviation, np.random.default_rng([options.seed, 3]), options.duration_s)
    except ValueError as exc:
        raise AsmcheckError(None, str(exc)) from None
    if options.duration_s is None:
        timeline = idle_until(timeline, _stop_time_s(procedure, timeline, options.seed))
    n_frames = int(np.floor(timeline.duration * options.fps))
    start_ns = 10**12 + options.seed * 7_919_000
    timing_rng = np.random.default_rng([options.seed, 4])
    times: dict[str, np.ndarray] = {}
    phases = {}
    for cam in rig:
        world = cam.name == rig.world_camera
        phase = 0 if world else int(timing_rng.uniform(0, 0.3 * NS / options.fps))
        t = _capture_times(n_frames, options.fps, start_ns, phase, 0.2e6 if world else 1.5e6, timing_rng)
        keep = timing_rng.random(n_frames) >= options.drop_rate
        keep[0] = True
        times[cam.name] = t[keep]
        phases[cam.name] = phase
    device_offset_ns = int(timing_rng.integers(1, 50) * 10**8)
    renderer = StationRenderer(rig, station, timeline)
    return Simulation(options, procedure, rig, station, timeline, renderer, start_ns, times, phases, device_offset_ns)


class LiveSensor:
    """One simulated camera as a live sensor: its own noise bank and generator, so each camera
    can run in its own thread (``recorder.sources.sim.SimSource``).

    Parameters
    ----------
    sim
        The planned simulation (scene, operator, rig).
    name
        Camera name in ``sim.rig``.
    """

    def __init__(self, sim: Simulation, name: str) -> None:
        cam = sim.rig[name]
        index = sim.rig.names.index(name)
        self.sim = sim
        self.name = name
        self.rng = np.random.default_rng([sim.options.seed, 6, index])
        self.bank = [_noise_pair(self.rng, (cam.height, cam.width, 3), 2.0) for _ in range(4)]
        dcam = sim.renderer.views[depth_view(cam)].camera
        self.depth_bank = [self.rng.standard_normal((dcam.height, dcam.width), dtype=F32) for _ in range(4)] if cam.kind == "rgbd" else []
        self.blur = 0.5 + 0.4 * sim.options.scale
        self.count = 0

    def capture(self, t_s: float) -> tuple[np.ndarray, np.ndarray | None]:
        """Render the camera at session time ``t_s``: BGR uint8 ``(H, W, 3)`` and, for the Kinect,
        depth uint16 ``(Hd, Wd)`` mm (0 = invalid) in its depth view (:func:`depth_view`); ``None``
        for a colour-only camera."""
        view = self.sim.renderer.render(self.name, t_s)
        up, down = self.bank[self.count % 4]
        image = cv2.subtract(cv2.add(cv2.GaussianBlur(view.layer.colour, (0, 0), self.blur), up), down)
        depth = None
        if self.depth_bank:
            dname = depth_view(self.sim.rig[self.name])
            layer = view.layer if dname == self.name else self.sim.renderer.render_depth(dname, t_s)
            noise = self.depth_bank[(self.count * 5 + 1) % 4]
            depth = sensor_depth(self.sim.renderer.views[dname], layer, noise, self.rng, self.sim.options.scale, self.sim.station.dark_part_ids())
        self.count += 1
        return image, depth


def simulate_session(
    out: str | Path,
    options: SimOptions,
    procedure: Procedure | None = None,
    rig: Rig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SimResult:
    """Render a simulated session into ``out`` (a new SESSION folder) with ``ground_truth/`` (:mod:`recorder.sim.truth`)."""
    out = Path(out)
    ensure_new_session_dir(out)
    sim = build_simulation(options, procedure, rig)
    procedure, rig, timeline, renderer, times, start_ns = sim.procedure, sim.rig, sim.timeline, sim.renderer, sim.times, sim.start_ns
    duration = timeline.duration
    colour_cams = list(rig)
    drift = options.kinect_drift_ppm * 1e-6
    device_offset_ns = sim.device_offset_ns
    streams = default_streams(rig, options.fps)
    noise_rng = np.random.default_rng([options.seed, 5])
    banks = {cam.name: [_noise_pair(noise_rng, (cam.height, cam.width, 3), 2.0) for _ in range(4)] for cam in colour_cams}
    depth_cams = {cam.name: renderer.views[depth_view(cam)].camera for cam in colour_cams if cam.kind == "rgbd"}
    depth_banks = {name: [noise_rng.standard_normal((d.height, d.width), dtype=F32) for _ in range(4)] for name, d in depth_cams.items()}
    blur = 0.5 + 0.4 * options.scale

    order = sorted((int(t), cam.name, i) for cam in colour_cams for i, t in enumerate(times[cam.name]))
    truth_rows: dict[str, dict[str, list]] = {
        c.name: {k: [] for k in ("joints3d", "joints2d", "visible", "bbox", "stage", "parts", "action")} for c in colour_cams
    }
    writer = SessionWriter.create(
        out,
        rig,
        procedure,
        streams,
        station=f"simulated (seed {options.seed}, operator {options.operator})",
        segment_s=options.segment_s,
        schema_version=1 if options.registered_depth else SESSION_SCHEMA_VERSION,
    )
    try:
        writer.event("simulation", host_time_ns=start_ns, options=asdict(options))
        for done, (t_ns, name, i) in enumerate(order):
            t_s = (t_ns - start_ns) / NS
            view = renderer.render(name, t_s)
            up, down = banks[name][(i * 7 + done) % 4]
            image = cv2.subtract(cv2.add(cv2.GaussianBlur(view.layer.colour, (0, 0), blur), up), down)
            cam = rig[name]
            device = round((t_ns - start_ns) * (1 + drift)) + device_offset_ns if cam.kind == "rgbd" else None
            writer.write(name, image, t_ns, device)
            if cam.kind == "rgbd":
                dname = depth_view(cam)
                layer = view.layer if dname == name else renderer.render_depth(dname, t_s)
                depth = sensor_depth(renderer.views[dname], layer, depth_banks[name][(i * 5 + 1) % 4], noise_rng, options.scale, sim.station.dark_part_ids())
                writer.write(f"{name}_depth", depth, t_ns, device)
            rows = truth_rows[name]
            rows["joints3d"].append(view.joints3d)
            rows["joints2d"].append(view.joints2d)
            rows["visible"].append(view.visible)
            rows["bbox"].append(view.bbox)
            rows["stage"].append(view.stage)
            rows["parts"].append(view.parts_mask)
            rows["action"].append(view.action)
            if progress is not None:
                progress(done + 1, len(order))
        for t_s, text, data in _prompts(procedure, timeline, options.seed):
            writer.event("prompt", host_time_ns=start_ns + round(t_s * NS), text=text, **data)
    except BaseException:
        writer.close("aborted")
        raise
    truth = _write_truth(out, options, procedure, rig, timeline, times, truth_rows, start_ns, device_offset_ns, sim.phases)
    writer.close("complete")
    write_derived_labels(out, len(procedure.stages))
    return SimResult(out, {s.name: len(times[s.camera]) for s in streams}, duration, truth)


def _segments_truth(timeline: Timeline, start_ns: int, kinect_times: np.ndarray) -> list[dict]:
    out: list[dict] = []
    for i, seg in enumerate(timeline.segments):
        if seg.action == 0:
            continue
        t0, t1 = float(timeline.starts[i]), float(timeline.starts[i + 1])
        if out and out[-1]["action"] == seg.action and out[-1]["kind"] == seg.kind and out[-1]["_end"] == t0:
            cur = out[-1]
        else:
            cur = {"action": seg.action, "kind": seg.kind, "phases": [], "_start": t0}
            out.append(cur)
        cur["_end"] = t1
        cur["phases"].append(seg.phase)
        if seg.phase == "grasp":
            cur["grasp_ns"] = start_ns + round(t1 * NS)
        if seg.release is not None:
            cur["release_ns"] = start_ns + round(t0 * NS)
    for cur in out:
        cur["start_ns"] = start_ns + round(cur.pop("_start") * NS)
        cur["end_ns"] = start_ns + round(cur.pop("_end") * NS)
        cur["completed"] = "release_ns" in cur
        cur["start_frame"] = int(np.searchsorted(kinect_times, cur["start_ns"]))
        cur["end_frame"] = int(np.searchsorted(kinect_times, cur["end_ns"], side="right") - 1)
    return out


def _write_truth(out: Path, options: SimOptions, procedure: Procedure, rig: Rig, timeline: Timeline, times, rows, start_ns, device_offset_ns, phases) -> dict:
    truth_dir(out).mkdir()
    world = rig.world_camera
    for name, r in rows.items():
        np.save(array_path(out, name, "time_ns"), times[name])
        np.save(array_path(out, name, "joints3d"), np.array(r["joints3d"], np.float64).reshape(-1, 21, 3))
        np.save(array_path(out, name, "joints2d"), np.array(r["joints2d"], np.float64).reshape(-1, 21, 2))
        np.save(array_path(out, name, "visible"), np.array(r["visible"], bool).reshape(-1, 21))
        np.save(array_path(out, name, "bbox"), np.array(r["bbox"], np.float64).reshape(-1, 4))
        np.save(array_path(out, name, "stage"), np.array(r["stage"], np.int16))
        np.save(array_path(out, name, "parts"), np.array(r["parts"], np.uint16))
        np.save(array_path(out, name, "action"), np.array(r["action"], np.int16))
    stages = np.array(rows[world]["stage"])
    change = np.flatnonzero(np.diff(stages)) + 1
    style = timeline.style
    truth = {
        "schema_version": TRUTH_SCHEMA_VERSION,
        "options": asdict(options),
        "procedure": procedure.name,
        "duration_s": round(timeline.duration, 6),
        "reference_stream": world,
        "frames": {name: len(times[name]) for name in rows},
        "deviations": timeline.deviations,
        "actions": _segments_truth(timeline, start_ns, times[world]),
        "stage_changes": [{"frame": 0, "time_ns": int(times[world][0]), "stage": int(stages[0])}]
        + [{"frame": int(i), "time_ns": int(times[world][i]), "stage": int(stages[i])} for i in change],
        "operator": {
            "id": style.operator,
            "hand_size_m": round(style.shape.size_m, 6),
            "speed": round(style.speed, 6),
            "skin_rgb": [round(c, 4) for c in style.shape.skin],
        },
        "clock": {"start_host_ns": start_ns, "kinect_device_offset_ns": device_offset_ns, "kinect_drift_ppm": options.kinect_drift_ppm, "phase_ns": phases},
        "files": "per colour stream <name>.{" + ",".join(ARRAYS) + "}.npy, one row per written frame",
    }
    truth_path(out).write_text(json.dumps(truth, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return truth
