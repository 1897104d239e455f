"""Write a session and whatever analysis it has into one Rerun recording (``analysis/review.rrd``).

Everything present is logged; what a session lacks (no keypoints yet, no stage models, no depth
stream) is skipped and said so in the summary. The recording embeds the default blueprint.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import rerun as rr

from analysis import actions as actions_step
from analysis import keypoints2d as kp2d_step
from analysis import keypoints3d as kp3d_step
from analysis import stages as stages_step
from analysis import sync as sync_step
from analysis.context import StepContext
from analysis.pipeline import Step
from recorder.config import Procedure
from recorder.session import Session, open_session
from review import layout
from review.log import (
    log_actions,
    log_depth,
    log_events,
    log_hand3d,
    log_jpeg_frames,
    log_keypoints2d,
    log_procedure,
    log_rig,
    log_stages,
    log_video,
    log_world,
    read_events,
)
from review.video import encode_h264, encode_jpeg

logger = logging.getLogger(__name__)

OUTPUT = "review.rrd"


@dataclass
class ReviewSummary:
    """What went into a recording."""

    path: Path
    frame_sets: int
    logged: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def size_bytes(self) -> int:
        return self.path.stat().st_size


def _frame_sets(session: Session, procedure: Procedure) -> sync_step.FrameSets:
    path = session.analysis_dir / sync_step.OUTPUT
    if path.exists():
        return sync_step.read_frame_sets(path)
    names = list(session.streams)
    return sync_step.match_frame_sets(
        {n: session.timestamps(n).host_time_ns for n in names}, {n: session.streams[n].spec.fps for n in names}, procedure.settings.sync
    )


def write_review(session: Session, procedure: Procedure, out: Path, progress: Callable[[int, int], None] | None = None) -> ReviewSummary:
    """Log ``session`` (streams, calibration, procedure, events, every analysis output present) to ``out``."""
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
    look_at = procedure.fixture.center_m if procedure.fixture is not None else None
    rec.save(out, default_blueprint=layout.blueprint([session.streams[n].spec.camera for n in colour], look_at))
    log_world(rec)
    log_rig(rec, rig)
    log_procedure(rec, procedure)
    summary.logged += ["cameras", "work areas"]
    total = len(colour) + len(depth_streams) + 1
    for done, name in enumerate(colour):
        spec = session.streams[name].spec
        idx = sets.frame_index[name]
        have = ~np.ma.getmaskarray(idx)
        if settings.video == "h264":
            mp4 = encode_h264(session.frames(name), spec.fps, spec.width, spec.height, crf=settings.crf)
            log_video(rec, spec.camera, mp4, frame[have], set_time[have], np.ma.getdata(idx)[have])
        else:
            pick = have & (frame % settings.jpeg_every == 0)
            wanted = {int(i): j for j, i in enumerate(np.ma.getdata(idx)[pick])}
            jpegs = [b""] * len(wanted)
            for i, image in enumerate(session.frames(name, 0, max(wanted) + 1 if wanted else 0)):
                if i in wanted:
                    jpegs[wanted[i]] = encode_jpeg(image, settings.jpeg_quality)
            log_jpeg_frames(rec, spec.camera, jpegs, frame[pick], set_time[pick])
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
        for i, image in enumerate(session.frames(name, 0, max(wanted) + 1 if wanted else 0)):
            if i in wanted:
                stack[wanted[i]] = cv2.resize(image, (w, h), interpolation=cv2.INTER_NEAREST)  # nearest: no invented depths at edges
        log_depth(rec, rig[spec.camera], stack, frame[pick], set_time[pick])
        summary.logged.append(f"{name} point cloud (every {settings.depth_every}th frame set, 1/{settings.depth_scale} size)")
        progress(len(colour) + done + 1, total)

    a = session.analysis_dir
    if (a / kp2d_step.OUTPUT).exists():
        kp = kp2d_step.load(a / kp2d_step.OUTPUT)
        for v, view in enumerate(kp["views"]):
            log_keypoints2d(rec, session.streams[str(view)].spec.camera, kp["px"][v], frame, set_time)
        summary.logged.append("2D keypoints")
    else:
        summary.skipped.append("2D keypoints (not analysed)")
    if (a / kp3d_step.OUTPUT).exists():
        k = kp3d_step.read_keypoints3d(a / kp3d_step.OUTPUT, all_hands=True)
        log_hand3d(rec, k["X"], k["n_views"], frame, set_time)
        summary.logged.append("3D hand")
    else:
        summary.skipped.append("3D hand (not analysed)")
    if (a / stages_step.OUTPUT).exists():
        table = stages_step.read_stages(a / stages_step.OUTPUT)
        views = [c.removeprefix("pred.") for c in table if c.startswith("pred.")]
        log_stages(rec, table, views, int(sets.time_ns[0]), [s.name for s in procedure.stages])
        summary.logged.append("stages")
    else:
        summary.skipped.append("stages (no stage models)")
    if (a / actions_step.OUTPUT).exists():
        log_actions(rec, json.loads((a / actions_step.OUTPUT).read_text(encoding="utf-8")), set_time)
        summary.logged.append("actions")
    else:
        summary.skipped.append("actions (no stages)")
    events = session.path / "events.jsonl"
    if events.exists():
        log_events(rec, read_events(events), sets.time_ns)
        summary.logged.append("events")
    rec.flush()
    rec.disconnect()
    progress(total, total)
    summary.seconds = time.perf_counter() - t0
    return summary


def run(ctx: StepContext) -> list[str]:
    """The ``review`` pipeline step."""
    s = write_review(ctx.session, ctx.procedure, ctx.output(OUTPUT), ctx.progress)
    lines = [f"{OUTPUT}: {s.size_bytes / 1e6:.1f} MB, {s.frame_sets} frame sets, in {s.seconds:.1f} s; logged: {', '.join(s.logged)}"]
    if s.skipped:
        lines.append(f"  not in it: {', '.join(s.skipped)}")
    return lines


def open_and_write(session_path: Path, procedure: Procedure, out: Path) -> ReviewSummary:
    """Write the recording of a session folder to ``out`` (``asmcheck review --save``)."""
    return write_review(open_session(session_path), procedure, out)


def _inputs(session: Session) -> list[Path]:
    a = session.analysis_dir
    outputs = [kp2d_step.OUTPUT, kp3d_step.OUTPUT, stages_step.OUTPUT, actions_step.OUTPUT, sync_step.OUTPUT]
    files = [session.path / "calibration.json", *(a / n for n in outputs if (a / n).exists())]
    files += [p for info in session.streams.values() for p in session.stream_files(info.name)]
    if (session.path / "events.jsonl").exists():
        files.append(session.path / "events.jsonl")
    return files


STEP = Step(
    name="review",
    help="everything above, as one Rerun recording (analysis/review.rrd) with the default layout",
    outputs=(OUTPUT,),
    inputs=_inputs,
    settings=lambda proc: {**asdict(proc.settings.review), "rerun": rr.__version__},
    run=run,
)
