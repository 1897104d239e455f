"""Calibration capture during a recording: one set of board images per pose held still."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from recorder.calibration_capture import CalibrationCapture, find_board
from recorder.capture import Recorder
from recorder.config import load_procedure
from recorder.record_options import RecordOptions
from recorder.rig import load_rig
from recorder.session import StreamSpec, open_session
from recorder.session_writer import SessionWriter
from recorder.sources.replay import ReplaySource
from recorder.sources.sim import SimClock


@pytest.mark.slow
def test_calibration_capture_saves_one_set_per_still_pose(calibration_boards: Path, tmp_path: Path) -> None:
    rig = load_rig(calibration_boards / "true_rig.json")
    truth = json.loads((calibration_boards / "truth.json").read_text())
    blurred = {Path(r["file"]).name for r in truth["images"] if r["blurred"]}
    sharp = [p.name for p in sorted((calibration_boards / "kinect").glob("sync_*.png")) if p.name not in blurred]
    views = {p: sum(find_board(cv2.imread(str(calibration_boards / cam.name / p)), (9, 6)) is not None for cam in rig) for p in sharp}
    # three poses the board is found in two views of (saved), one it is not (skipped)
    poses = [p for p in sharp if views[p] >= 2][:3] + [p for p in sharp if views[p] < 2][:1]
    expected = sum(views[p] >= 2 for p in poses)
    assert expected == 3 and len(poses) == 4, views
    images = {cam.name: [cv2.imread(str(calibration_boards / cam.name / p)) for p in poses] for cam in rig}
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


def _spec(cam) -> StreamSpec:
    return StreamSpec(cam.name, "colour", cam.name, cam.width, cam.height, 30.0)
