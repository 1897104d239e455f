"""The analysis pipeline end to end on a small simulated session, import of videos, CSV export."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, SHARED_DATA, needs_hand_model

from analysis.hands.fusion import REASONS
from analysis.hands.keypoints3d import read_keypoints3d
from analysis.pipeline.runner import run_pipeline, step_names
from recorder.errors import AsmcheckError

needs_model = needs_hand_model
CLIP = SHARED_DATA / "hands" / "stereo_clip"


@needs_model
def test_full_pipeline_on_a_simulated_session(tmp_path: Path) -> None:
    from recorder.sim.station import SimOptions, simulate_session

    session = simulate_session(tmp_path / "s", SimOptions(seed=4, scale=0.35, fps=5.0)).path
    outcomes = run_pipeline(session, overrides=["settings.keypoints.detection_confidence=0.5"])
    assert [o.name for o in outcomes] == step_names() == ["sync", "keypoints2d", "depth", "keypoints3d", "smooth", "stages", "actions", "score", "verdict"]
    by = {o.name: o for o in outcomes}
    assert by["stages"].status == "skipped" and "no stage models" in by["stages"].reason
    assert all(by[n].status == "skipped" and "needs the stages step" in by[n].reason for n in ("actions", "score", "verdict"))
    k = read_keypoints3d(session / "analysis" / "keypoints3d.parquet")
    T = len(k["time_ns"])
    assert k["X"].shape == (T, 21, 3) and T > 50
    assert set(np.unique(k["reason"])) <= set(REASONS)
    assert np.all(np.isnan(k["X"][~k["valid"]]))
    again = run_pipeline(session, overrides=["settings.keypoints.detection_confidence=0.5"])
    assert all(o.status == "skipped" for o in again)
    assert [o.reason for o in again][:5] == ["up to date"] * 5


@needs_model
@pytest.mark.skipif(not CLIP.is_dir(), reason=f"real two-camera clip not found at {CLIP}")
def test_real_clip_import_analyze_export(tmp_path: Path) -> None:
    def asm(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "asmcheck", *args], capture_output=True, text=True, cwd=REPO, timeout=600)

    session = tmp_path / "clip"
    media = CLIP / "media"
    r = asm(
        "import",
        str(session),
        "--video",
        str(media / "cam0_test.mp4"),
        "--video",
        str(media / "cam1_test.mp4"),
        "--calibration",
        str(CLIP / "camera_parameters"),
    )
    assert r.returncode == 0, r.stderr
    r = asm("analyze", str(session), "--set", "settings.keypoints.detection_confidence=0.5")
    assert r.returncode == 0, r.stderr
    k = read_keypoints3d(session / "analysis" / "keypoints3d.parquet")
    assert k["valid"][:, 0].mean() >= 0.95
    assert np.nanmedian(k["reproj_px"]) <= 2.0
    csv = tmp_path / "clip.csv"
    r = asm("export", str(session), "--csv", str(csv))
    assert r.returncode == 0, r.stderr
    header = csv.read_text().splitlines()[0].split(",")
    assert header[:4] == ["set_index", "time_ns", "wrist_x_m", "wrist_y_m"] and len(header) == 2 + 63


def test_import_rejects_mismatched_videos(tmp_path: Path) -> None:
    import av

    from recorder.importer import import_videos
    from recorder.rig import default_rig, save_rig

    video = tmp_path / "v.mkv"
    with av.open(str(video), "w") as c:
        s = c.add_stream("mjpeg", rate=30)
        s.width, s.height, s.pix_fmt = 64, 48, "yuvj420p"
        for _ in range(3):
            for p in s.encode(av.VideoFrame.from_ndarray(np.zeros((48, 64, 3), np.uint8), format="bgr24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    rig = save_rig(default_rig(), tmp_path / "rig.json")
    with pytest.raises(AsmcheckError, match="has 3 cameras but 1 videos"):
        import_videos(tmp_path / "s1", [video], rig)
    with pytest.raises(AsmcheckError, match="is 64x48 but camera 'kinect' is calibrated for 1920x1080"):
        import_videos(tmp_path / "s2", [video, video, video], rig)
    with pytest.raises(AsmcheckError, match="video file not found"):
        import_videos(tmp_path / "s3", [tmp_path / "none.mp4"], rig)
