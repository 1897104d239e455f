"""Write a session and whatever analysis it has into one Rerun recording (``analysis/review.rrd``).

Everything present is logged; what a session lacks (no keypoints yet, no stage models, no depth
stream) is skipped and said so in the summary. A damaged segment's frames are black in the video and
absent from the JPEG frames and point clouds; the summary lists the segment. The recording embeds the
default blueprint.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import rerun as rr

from analysis.hands import keypoints2d as kp2d_step
from analysis.hands import keypoints3d as kp3d_step
from analysis.pipeline import sync as sync_step
from analysis.pipeline.context import StepContext
from analysis.pipeline.runner import STEPS as PIPELINE_STEPS
from analysis.pipeline.runner import Step
from analysis.pipeline.sync import read_frame_sets
from analysis.pipeline.workers import worker_pool
from analysis.similarity.features import resample
from analysis.stages import step as stages_step
from analysis.stages.datasets import fixture_roi
from analysis.stages.model_files import read_manifest
from analysis.verdict import actions as actions_step
from analysis.verdict import score as score_step
from analysis.verdict import verdict as verdict_step
from analysis.verdict.templates import Template, load_template, template_dir
from recorder.config import Procedure
from recorder.errors import AsmcheckError
from recorder.session import Session, open_session
from recorder.video import DamagedSegment
from review import layout
from review.blueprint import blueprint
from review.log import (
    log_actions,
    log_crop_box,
    log_depth,
    log_events,
    log_hand3d,
    log_jpeg_frames,
    log_keypoints2d,
    log_procedure,
    log_rig,
    log_stages,
    log_template_hand,
    log_video,
    log_world,
    read_events,
)
from review.template_ghost import place_at_start
from review.truth_log import log_truth
from review.verdict_log import log_similarity, log_verdict
from review.video import encode_h264, encode_jpeg, encode_view, every_frame

logger = logging.getLogger(__name__)

OUTPUT = "review.rrd"


@dataclass
class ReviewSummary:
    """What went into a recording."""

    path: Path
    frame_sets: int
    logged: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    damaged: list[DamagedSegment] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def size_bytes(self) -> int:
        return self.path.stat().st_size

    def note_damage(self, damage: DamagedSegment) -> None:
        """Note a damaged segment the recording was written without."""
        if damage not in self.damaged:
            self.damaged.append(damage)


def _frame_sets(session: Session, procedure: Procedure) -> sync_step.FrameSets:
    path = session.analysis_dir / sync_step.OUTPUT
    if path.exists():
        return sync_step.read_frame_sets(path)
    names = list(session.streams)
    return sync_step.match_frame_sets(
        {n: session.timestamps(n).host_time_ns for n in names}, {n: session.streams[n].spec.fps for n in names}, procedure.settings.sync
    )


def _encode_views(session: Session, names: list[str], width: int, crf: int, workers: int | None) -> dict[str, tuple[bytes, list[DamagedSegment]]]:
    """:func:`encode_view` of each stream, in parallel processes (one per stream, at most ``workers``; ``None``: one per CPU)."""
    n = max(1, min(len(names), workers or os.cpu_count() or 1))
    with worker_pool(n) as pool:
        futures = {name: pool.submit(encode_view, session.path, name, width, crf) for name in names}
        return {name: fut.result() for name, fut in futures.items()}


def write_review(
    session: Session, procedure: Procedure, out: Path, progress: Callable[[int, int], None] | None = None, workers: int | None = None
) -> ReviewSummary:
    """Log ``session`` (streams, calibration, procedure, events, every analysis output present) to ``out``;
    the H.264 videos of the views are encoded in up to ``workers`` processes (``None``: one per CPU)."""
    t0 = time.perf_counter()
    progress = progress or (lambda done, total: None)
    settings = procedure.settings.review
    sets = _frame_sets(session, procedure)
    T = len(sets)
    frame = np.arange(T, dtype=np.int64)
    set_time = sets.time_ns - sets.time_ns[0]
    colour = [n for n, i in session.streams.items() if i.spec.kind == "colour"]
    depth_streams = [n for n, i in session.streams.items() if i.spec.kind == "depth"]
    rig = session.rig()
    summary = ReviewSummary(Path(out), T)

    rec = rr.RecordingStream(layout.APPLICATION_ID, recording_id=f"{session.path.name}-{session.meta.get('start_time_utc', '')}")
    template = load_template(procedure) if (session.analysis_dir / actions_step.OUTPUT).exists() else None
    if template is not None and template.session.resolve() == session.path.resolve():
        template = None
    cameras = [session.streams[n].spec.camera for n in colour]
    a = session.analysis_dir
    joints = kp3d_step.read_keypoints3d(a / kp3d_step.OUTPUT)["X"].reshape(-1, 3) if (a / kp3d_step.OUTPUT).exists() else None
    layout_ = blueprint(
        cameras,
        [session.streams[n].spec.camera for n in depth_streams],
        procedure,
        template is not None,
        (a / verdict_step.OUTPUT).exists(),
        joints,
        settings.show_truth,
    )
    rec.save(out, default_blueprint=layout_)
    log_world(rec)
    log_rig(rec, rig)
    log_procedure(rec, procedure)
    summary.logged += ["cameras", "work areas"]
    total = len(colour) + len(depth_streams) + 1
    videos = _encode_views(session, colour, settings.width, settings.crf, workers) if settings.video == "h264" else {}
    for done, name in enumerate(colour):
        spec = session.streams[name].spec
        idx = sets.frame_index[name]
        have = ~np.ma.getmaskarray(idx)
        if settings.video == "h264":
            mp4, damaged = videos[name]
            for damage in damaged:
                logger.warning("%s", damage.message)
                summary.note_damage(damage)
            log_video(rec, layout.image(spec.camera), mp4, frame[have], set_time[have], np.ma.getdata(idx)[have])
        else:
            pick = have & (frame % settings.jpeg_every == 0)
            wanted = {int(i): j for j, i in enumerate(np.ma.getdata(idx)[pick])}
            jpegs = [b""] * len(wanted)
            for i, image in session.readable_frames(name, 0, max(wanted) + 1 if wanted else 0, summary.note_damage):
                if i in wanted:
                    jpegs[wanted[i]] = encode_jpeg(image, settings.jpeg_quality)
            got = np.array([bool(b) for b in jpegs], bool)
            log_jpeg_frames(rec, spec.camera, [b for b in jpegs if b], frame[pick][got], set_time[pick][got])
        summary.logged.append(f"{name} video ({settings.video})")
        progress(done + 1, total)
    for done, name in enumerate(depth_streams):
        if settings.depth_every == 0:
            summary.skipped.append(f"{name} point cloud (settings.review.depth_every = 0)")
            continue
        spec = session.streams[name].spec
        idx = sets.frame_index[name]
        pick = ~np.ma.getmaskarray(idx) & (frame % settings.depth_every == 0)
        wanted = {int(i): j for j, i in enumerate(np.ma.getdata(idx)[pick])}
        w, h = spec.width // settings.depth_scale, spec.height // settings.depth_scale
        stack = np.zeros((len(wanted), h, w), np.uint16)
        got = np.zeros(len(wanted), bool)
        for i, image in session.readable_frames_at(name, wanted, summary.note_damage):
            stack[wanted[i]] = cv2.resize(image, (w, h), interpolation=cv2.INTER_NEAREST)  # nearest: no invented depths at edges
            got[wanted[i]] = True
        log_depth(rec, spec.camera, session.depth_camera(name), stack[got], frame[pick][got], set_time[pick][got])
        summary.logged.append(f"{name} point cloud (every {settings.depth_every}th frame set, 1/{settings.depth_scale} size)")
        progress(len(colour) + done + 1, total)

    if (a / kp2d_step.OUTPUT).exists():
        kp = kp2d_step.load(a / kp2d_step.OUTPUT)
        for v, view in enumerate(kp["views"]):
            log_keypoints2d(rec, session.streams[str(view)].spec.camera, kp["px"][v], frame, set_time)
        summary.logged.append("2D keypoints")
    else:
        summary.skipped.append("2D keypoints (not analysed)")
    summary.logged += _log_crop_boxes(rec, procedure, rig, cameras)
    hand = None
    if (a / kp3d_step.OUTPUT).exists():
        k = kp3d_step.read_keypoints3d(a / kp3d_step.OUTPUT, all_hands=True)
        log_hand3d(rec, k["X"], k["n_views"], frame, set_time)
        hand = k["X"][:, 0]
        summary.logged.append("3D hand")
    else:
        summary.skipped.append("3D hand (not analysed)")
    active = None
    if (a / stages_step.OUTPUT).exists():
        table = stages_step.read_stages(a / stages_step.OUTPUT)
        views = [c.removeprefix("pred.") for c in table if c.startswith("pred.")]
        log_stages(rec, table, views, int(sets.time_ns[0]), [s.name for s in procedure.stages])
        active = np.full(T, np.nan)
        active[np.asarray(table["set_index"], np.int64)] = np.asarray(table["active"], float)
        summary.logged.append("stages")
    else:
        summary.skipped.append("stages (no stage models)")
    acts = actions_step.read_actions(session.path) if (a / actions_step.OUTPUT).exists() else None
    if acts is not None:
        log_actions(rec, acts, set_time)
        summary.logged.append("actions")
    else:
        summary.skipped.append("actions (no stages)")
    if acts is not None:
        if template is None:
            summary.skipped.append(f"template (none registered under {template_dir(procedure)}, or the session is the template itself)")
        else:
            X, src = align_template(template, acts["actions"], T)
            if hand is not None:
                X = place_at_start(X, hand, acts["actions"])
            log_template_hand(rec, X, frame, set_time)
            summary.logged.append("template hand")
            summary.logged += _log_template_videos(rec, template, src, frame, set_time, settings.crf, summary.note_damage)
    scores = score_step.read_scores(session.path) if (a / score_step.OUTPUT).exists() else None
    if scores is not None:
        log_similarity(rec, scores)
        summary.logged.append("similarity per action")
    if (a / verdict_step.OUTPUT).exists():
        log_verdict(rec, verdict_step.read_report(session.path), scores, set_time, active)
        summary.logged.append("verdict")
    else:
        summary.skipped.append("verdict (no similarity model or template)")
    reference = sets.frame_index[colour[0]] if colour else None
    summary.logged += log_truth(rec, session, reference, frame, set_time) if reference is not None else []
    events = session.path / "events.jsonl"
    if events.exists():
        log_events(rec, read_events(events), sets.time_ns)
        summary.logged.append("events")
    rec.flush()
    rec.disconnect()
    progress(total, total)
    summary.seconds = time.perf_counter() - t0
    return summary


def _log_crop_boxes(rec: rr.RecordingStream, procedure: Procedure, rig, cameras: list[str]) -> list[str]:
    """The stage models' crop box in every view (classification models and a fixture only)."""
    models = procedure.settings.stages.models
    if not models or procedure.fixture is None or not (Path(models) / "manifest.json").is_file():
        return []
    spec = read_manifest(Path(models))
    if spec.task != "classify":
        return []
    for c in cameras:
        log_crop_box(rec, c, fixture_roi(rig[c], procedure, spec.roi.margin_m, spec.roi.height_m))
    return ["stage crop boxes"]


def align_template(template: Template, actions: list[dict], T: int) -> tuple[np.ndarray, np.ndarray]:
    """The template's hand time-aligned to the session's actions: ``(T, 21, 3)`` metres (NaN outside
    actions the template has) and ``(T,)`` the template frame set shown at each frame set (-1: none).
    Each template action is stretched linearly over the session's action."""
    X = np.full((T, 21, 3), np.nan)
    src = np.full(T, -1, np.int64)
    for act in actions:
        k = int(act["action"])
        if k not in template.actions:
            continue
        s, e = int(act["start_set"]), min(int(act["end_set"]), T - 1)
        n = e - s + 1
        joints = template.joints[k]
        pos = np.linspace(0.0, len(joints) - 1, n)
        X[s : e + 1] = resample(joints, n)
        src[s : e + 1] = template.actions[k]["start_set"] + np.round(pos).astype(np.int64)
    return X, src


def _log_template_videos(
    rec: rr.RecordingStream,
    template: Template,
    src: np.ndarray,
    frame: np.ndarray,
    set_time: np.ndarray,
    crf: int,
    on_damage: Callable[[DamagedSegment], None],
) -> list[str]:
    """The template session's camera videos, time-aligned, at half size, as ``template/cams/<cam>/image``
    (black where a damaged segment of the template lost the frame)."""
    try:
        tsession = open_session(template.session)
    except AsmcheckError as exc:
        logger.warning("template videos left out: %s", exc.message)
        return []
    tsets = read_frame_sets(tsession.analysis_dir / sync_step.OUTPUT)
    shown = np.flatnonzero(src >= 0)
    out = []
    for name, info in tsession.streams.items():
        if info.spec.kind != "colour":
            continue
        idx = tsets.frame_index[name]
        cam_frame = np.where(np.ma.getmaskarray(idx)[src[shown]], -1, np.ma.getdata(idx)[src[shown]])
        keep = cam_frame >= 0
        if not keep.any():
            continue
        need = cam_frame[keep]
        w, h = -(-info.spec.width // 2), -(-info.spec.height // 2)

        def frames(need=need, name=name):
            cache: dict[int, np.ndarray] = {}
            runs = np.split(need, np.flatnonzero(np.diff(need) < 0) + 1)  # non-decreasing runs (one per action)
            for run_ in runs:
                lo, hi = int(run_.min()), int(run_.max())
                cache = {lo + i: f for i, f in enumerate(every_frame(tsession, name, on_damage, lo, hi + 1, reduction=2))}
                for i in run_:
                    yield cache[int(i)]

        mp4 = encode_h264(frames(), info.spec.fps, w, h, crf=crf)
        log_video(rec, layout.template_image(info.spec.camera), mp4, frame[shown][keep], set_time[shown][keep], np.arange(int(keep.sum())))
        out.append(f"template {name} video")
    return out


def run(ctx: StepContext, workers: int | None = None) -> list[str]:
    """The ``review`` pipeline step; the videos are encoded in ``workers`` processes (``None``: the context's)."""
    s = write_review(ctx.session, ctx.procedure, ctx.output(OUTPUT), ctx.progress, workers or ctx.workers)
    for damage in s.damaged:
        ctx.note_damage(damage)
    lines = [f"{OUTPUT}: {s.size_bytes / 1e6:.1f} MB, {s.frame_sets} frame sets, in {s.seconds:.1f} s; logged: {', '.join(s.logged)}"]
    if s.skipped:
        lines.append(f"  not in it: {', '.join(s.skipped)}")
    return lines


def _inputs(session: Session) -> list[Path]:
    a = session.analysis_dir
    outputs = [kp2d_step.OUTPUT, kp3d_step.OUTPUT, stages_step.OUTPUT, actions_step.OUTPUT, sync_step.OUTPUT, score_step.OUTPUT, verdict_step.OUTPUT]
    files = [session.path / "calibration.json", *(a / n for n in outputs if (a / n).exists())]
    files += [p for info in session.streams.values() for p in session.stream_files(info.name)]
    if (session.path / "events.jsonl").exists():
        files.append(session.path / "events.jsonl")
    return files


def _template_stamp(procedure: Procedure) -> list[int] | None:
    """Size and mtime of the procedure's template (a new template rewrites the recording)."""
    path = template_dir(procedure) / "template.json"
    return [path.stat().st_size, path.stat().st_mtime_ns] if path.exists() else None


STEP = Step(
    name="review",
    help="everything above, as one Rerun recording (analysis/review.rrd) with the default layout",
    outputs=(OUTPUT,),
    inputs=_inputs,
    settings=lambda proc: {**asdict(proc.settings.review), "rerun": rr.__version__, "template": _template_stamp(proc)},
    run=run,
)

#: what ``asmcheck analyze`` runs: every analysis step, then the review recording
ANALYZE_STEPS: tuple[Step, ...] = (*PIPELINE_STEPS, STEP)
