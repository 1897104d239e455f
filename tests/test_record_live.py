"""Recorder observers: calibration capture, the live Rerun view and live analysis (real clip)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import REPO, SHARED_DATA, needs_hand_model, small_rig

from recorder.calibration_capture import CalibrationCapture, find_board
from recorder.capture import Recorder
from recorder.config import load_procedure, procedure_from_dict, procedure_to_toml, read_toml
from recorder.record_options import RecordOptions
from recorder.rig import scaled_rig
from recorder.session import open_session
from recorder.session_writer import SessionWriter
from recorder.sources.replay import ReplaySource
from recorder.sources.sim import SimClock

CLIP = SHARED_DATA / "hands" / "stereo_clip"


def test_calibration_capture_saves_one_set_per_still_pose(tmp_path: Path) -> None:
    from recorder.rig import default_rig
    from recorder.sim.calibration import simulate_calibration

    rig = scaled_rig(default_rig(), 0.5)
    sim = simulate_calibration(tmp_path / "boards", (9, 6), 25.0, captures=4, seed=3, scale=0.5, blurred_fraction=0.0)
    poses = sorted(p.name for p in (sim.path / "kinect").glob("sync_*.png"))
    images = {cam.name: [cv2.imread(str(sim.path / cam.name / p)) for p in poses] for cam in rig}
    seen = [sum(find_board(images[c][k], (9, 6)) is not None for c in images) for k in range(len(poses))]
    expected = sum(s >= 2 for s in seen)
    assert expected >= 2, seen
    # a session in which each pose is held still for one second
    session_path = tmp_path / "held"
    with SessionWriter.create(session_path, rig, load_procedure(), [_spec(cam) for cam in rig], mode="calibration") as writer:
        for k in range(len(poses)):
            for i in range(30):
                t = 10**9 + (k * 30 + i) * 33_333_333
                for cam in rig:
                    writer.write(cam.name, images[cam.name][k], t)
    session = open_session(session_path)
    capture = CalibrationCapture(tmp_path / "out" / "captures", {c.name: c.name for c in rig}, (9, 6), min_views=2)
    clock = SimClock()
    sources = [ReplaySource(session, cam.name, clock) for cam in rig]
    Recorder(
        tmp_path / "out", sources, rig, load_procedure(), RecordOptions(min_free_mb=1, tap_fps=10, mode="calibration"), guide=False, observers=[capture]
    ).run()
    assert capture.saved == expected
    names = {cam: sorted(p.name for p in (tmp_path / "out" / "captures" / cam).glob("*.png")) for cam in ("kinect", "left", "right")}
    every = set().union(*names.values())
    assert len(every) == expected and all(set(v) <= every for v in names.values())
    assert json.loads((tmp_path / "out" / "session.json").read_text())["mode"] == "calibration"


def _spec(cam):
    from recorder.session import StreamSpec

    return StreamSpec(cam.name, "colour", cam.name, cam.width, cam.height, 30.0)


def test_live_view_logs_views_prompts_and_stage(tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    from review.live_view import LIVE_STAGE, LiveView

    rig = small_rig()
    rrd = tmp_path / "live.rrd"
    view = LiveView(rig, load_procedure(), save=rrd)
    for k in range(5):
        images = {cam.name: np.full((cam.height, cam.width, 3), 40 * k, np.uint8) for cam in rig}
        images["kinect_depth"] = np.zeros((64, 96), np.uint16)
        view.on_frame_set(10**9 + k * 200_000_000, images)
    view.on_event({"host_time_ns": 10**9 + 300_000_000, "kind": "prompt", "text": "Please proceed to Area 1"})
    view.on_event({"host_time_ns": 10**9 + 500_000_000, "kind": "live", "trigger": "stage", "value": 2})
    view.close()
    store = RrdReader(str(rrd)).stream().collect()
    images = store.reader(index="time", contents="/world/cams/left/image").to_arrow_table()
    assert len(images) == 5
    texts = store.reader(index="time", contents="/events").to_arrow_table().column("/events:TextLog:text").to_pylist()
    assert ["Please proceed to Area 1"] in texts
    stage = store.reader(index="time", contents=f"/{LIVE_STAGE}").to_arrow_table().column(f"/{LIVE_STAGE}:Scalars:scalars").to_pylist()
    assert [v for v in stage if v] == [[2.0]]


@pytest.mark.slow
def test_live_viewer_listens_on_loopback_only(tmp_path: Path) -> None:
    from review.live_view import LiveView, start_viewer
    from review.viewer import free_port

    port = free_port()
    viewer = start_viewer("127.0.0.1", port, web=True)
    try:
        listening = subprocess.run(["ss", "-ltnp"], capture_output=True, text=True).stdout
        lines = [ln for ln in listening.splitlines() if f"pid={viewer.process.pid}," in ln]
        assert lines and all("127.0.0.1:" in ln for ln in lines), lines
        view = LiveView(small_rig(), load_procedure(), url=viewer.url)
        view.on_frame_set(10**9, {"left": np.zeros((64, 96, 3), np.uint8)})
        view.close()
        assert viewer.process.poll() is None
        again = start_viewer("127.0.0.1", port, web=True)  # a viewer already listening is reused, not started twice
        assert again.process is None
    finally:
        viewer.stop()


@needs_hand_model
@pytest.mark.skipif(not CLIP.is_dir(), reason=f"real two-camera clip not found at {CLIP}")
def test_live_analysis_sees_the_real_hand_enter_an_area(tmp_path: Path) -> None:
    """Replay the real clip as a live source; live analysis moves the prompts on when the hand enters area 1."""
    from analysis.pipeline.live_analysis import LiveAnalysis
    from recorder.importer import import_videos

    media = CLIP / "media"
    session_path = import_videos(tmp_path / "clip", [media / "cam0_test.mp4", media / "cam1_test.mp4"], CLIP / "camera_parameters")
    session = open_session(session_path)
    rig = session.rig()
    loose = procedure_from_dict(read_toml(session_path / "procedure.toml"), overrides=["settings.keypoints.detection_confidence=0.5"])
    probe = LiveAnalysis(rig, loose)
    palms = []
    frames = {name: list(session.frames(name, 0, 120)) for name in session.streams}
    ts = session.timestamps(rig.names[0]).host_time_ns
    for i in range(0, 120, 6):
        px = probe.hand_px({n: f[i] for n, f in frames.items()}, int((ts[i] - ts[0]) // 1_000_000))
        if np.isfinite(px[:, 0, 0]).all():
            from analysis.hands.fusion import fuse_points

            palms.append(np.nanmean(fuse_points(rig, px[:, [0, 5, 9, 13, 17]], None).X, axis=0))
    probe.close()
    assert len(palms) >= 8
    palms = np.array(palms)
    centre = (palms.min(axis=0) + palms.max(axis=0)) / 2  # the clip's calibration is not in metres: size the area from the hand's path
    size = 1.5 * np.ptp(palms, axis=0) + 0.1
    data = read_toml(session_path / "procedure.toml")
    data["areas"][0]["center_m"] = [float(v) for v in centre]
    data["areas"][0]["size_m"] = [float(v) for v in size]
    for a in data["areas"][1:]:
        a["center_m"] = [float(centre[0]) + 10 * float(size.max()), float(centre[1]), float(centre[2])]
    proc = procedure_from_dict(data, overrides=["settings.keypoints.detection_confidence=0.5"])
    toml = tmp_path / "procedure.toml"
    toml.write_text(procedure_to_toml(proc))
    out = tmp_path / "live"
    r = subprocess.run(
        [sys.executable, "-m", "asmcheck", "record", str(out), "--source", f"replay:{session_path}", "--live", "--procedure", str(toml)],
        capture_output=True, text=True, cwd=REPO, timeout=300, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    live = [e for e in events if e["kind"] == "live"]
    assert live and live[0]["trigger"] == "area" and live[0]["value"] == 1
    prompts = [e["text"] for e in events if e["kind"] == "prompt"]
    assert prompts[:2] == [proc.actions[0].prompt, "Recording initiated"]
    assert open_session(out).complete
