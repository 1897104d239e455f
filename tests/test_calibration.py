"""Chessboard calibration: real OpenCV stereo images, simulator renders, orientation, curation, bad input, the calibrate command."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import SHARED_DATA, run_main

from analysis.calibration.boards import CalibSettings, Detection, canonical_orientation, detect_corners
from analysis.calibration.calibrate import calibrate_rig
from analysis.calibration.intrinsics import calibrate_intrinsics
from recorder.errors import AsmcheckError, CalibrationError
from recorder.rig import default_rig, load_rig

STEREO = SHARED_DATA / "calibration" / "opencv_stereo"
needs_stereo = pytest.mark.skipif(not STEREO.is_dir(), reason=f"real chessboard images not found at {STEREO}")
SETTINGS = CalibSettings(pattern=(9, 6), square_mm=25.0)


def _stereo_dir(tmp_path: Path) -> Path:
    """OpenCV's left/right set arranged as DIR/left/NN.jpg and DIR/right/NN.jpg."""
    root = tmp_path / "stereo"
    for side in ("left", "right"):
        (root / side).mkdir(parents=True)
        for f in sorted(STEREO.glob(f"{side}*.jpg")):
            shutil.copy(f, root / side / f.name.removeprefix(side))
    return root


def _opencv_fx(name: str) -> tuple[float, float]:
    fs = cv2.FileStorage(str(STEREO / "intrinsics.yml"), cv2.FILE_STORAGE_READ)
    K = fs.getNode(name).mat()
    fs.release()
    return float(K[0, 0]), float(K[1, 1])


@needs_stereo
def test_real_stereo_set(tmp_path: Path) -> None:
    result = calibrate_rig(_stereo_dir(tmp_path), SETTINGS)
    cams = result.report["cameras"]
    for cam, ref in (("left", "M1"), ("right", "M2")):
        assert cams[cam]["rms_px"] < 0.5
        fx, fy = _opencv_fx(ref)
        assert abs(cams[cam]["fx"] / fx - 1) < 0.01 and abs(cams[cam]["fy"] / fy - 1) < 0.01
    assert result.report["extrinsics"]["right"]["stereo_rms_px"] < 0.6
    assert abs(result.report["board"]["edge_mean_error_mm"]) < 0.5
    assert result.rig.world_camera == "left" and result.rig.names == ("left", "right")


@needs_stereo
def test_orientation_is_canonical_under_a_180_degree_turn() -> None:
    gray = cv2.imread(str(STEREO / "left01.jpg"), cv2.IMREAD_GRAYSCALE)
    turned = cv2.rotate(gray, cv2.ROTATE_180)
    h, w = gray.shape
    raw_a, _ = detect_corners(gray, (9, 6))
    raw_b, _ = detect_corners(turned, (9, 6))
    a, _ = canonical_orientation(gray, raw_a, (9, 6))
    b, _ = canonical_orientation(turned, raw_b, (9, 6))
    b_back = np.column_stack([w - 1 - b[:, 0], h - 1 - b[:, 1]])
    assert np.abs(a - b_back).max() < 0.5  # the same physical corner gets the same index
    # a detection that starts from the board's other end is put back in order
    again, flipped = canonical_orientation(gray, raw_a[::-1].copy(), (9, 6))
    assert flipped and np.abs(again - a).max() == 0


@needs_stereo
def test_curation_rejects_blurred_and_misdetected(tmp_path: Path) -> None:
    root = _stereo_dir(tmp_path)
    left = root / "left"
    shutil.rmtree(root / "right")
    sharp = cv2.imread(str(left / "03.jpg"), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(left / "03blur.png"), cv2.GaussianBlur(sharp, (0, 0), 2.2))
    result = calibrate_rig(root, CalibSettings(pattern=(9, 6), square_mm=25.0, intrinsics_only=True))
    rejected = {r["file"]: r["reason"] for r in result.report["cameras"]["left"]["rejected"]}
    assert rejected["03blur.png"].startswith("blurred")
    dets = [d for d in result.detections["left"] if d.usable]
    rng = np.random.default_rng(0)
    bad = dets[4]
    bad.corners = bad.corners + rng.normal(0, 4.0, bad.corners.shape)  # a wrong detection
    out = calibrate_intrinsics(dets, (640, 480), SETTINGS)
    assert bad.rejected.startswith("reprojection outlier")
    assert out.rms_px < 0.5 and sum(d.usable for d in dets) == len(dets) - 1


def test_curation_keeps_min_images() -> None:
    obj = SETTINGS.object_points()
    cam = default_rig()["left"]
    rng = np.random.default_rng(1)
    dets = []
    for i in range(9):
        rvec = rng.normal(0, 0.3, 3)
        tvec = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05), rng.uniform(0.5, 0.8)])
        px, _ = cv2.projectPoints(obj, rvec, tvec, cam.K, cam.dist)
        dets.append(Detection("left", Path(f"{i}.png"), str(i), px.reshape(-1, 2) + rng.normal(0, 2.0 if i < 3 else 0.05, (54, 2))))
    calibrate_intrinsics(dets, cam.image_size, CalibSettings(pattern=(9, 6), square_mm=25.0, min_images=8))
    assert sum(d.usable for d in dets) == 8


@pytest.mark.slow
def test_simulated_rig_is_recovered(calibration_boards: Path) -> None:
    result = calibrate_rig(calibration_boards, SETTINGS)
    true = load_rig(calibration_boards / "true_rig.json")
    truth = json.loads((calibration_boards / "truth.json").read_text())
    blurred = {r["file"].split("/")[1] for r in truth["images"] if r["blurred"]}
    for cam in result.rig:
        t = true[cam.name]
        assert abs(cam.K[0, 0] / t.K[0, 0] - 1) < 0.005 and abs(cam.K[1, 1] / t.K[1, 1] - 1) < 0.005
        angle = np.degrees(np.arccos(np.clip((np.trace(cam.R @ t.R.T) - 1) / 2, -1, 1)))
        assert angle < 0.2, (cam.name, angle)
        assert np.linalg.norm(cam.t - t.t) < 0.004, (cam.name, cam.t - t.t)  # half-scale renders
        rejected = result.report["cameras"][cam.name]["rejected"]
        for r in rejected:
            if r["reason"].startswith("blurred"):
                assert r["file"] in blurred
    assert result.report["board"]["edge_mean_error_mm"] < 0.3


def _write_images(folder: Path, images: list[np.ndarray]) -> None:
    folder.mkdir(parents=True)
    for i, img in enumerate(images):
        cv2.imwrite(str(folder / f"{i:02d}.png"), img)


def test_bad_inputs(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    noise = [rng.integers(0, 255, (120, 160), dtype=np.uint8) for _ in range(3)]
    _write_images(tmp_path / "noise" / "cam", noise)
    with pytest.raises(CalibrationError, match="no 9x6 chessboard found in any of 3 images"):
        calibrate_rig(tmp_path / "noise", SETTINGS)
    with pytest.raises(CalibrationError, match="no camera subfolders with images"):
        calibrate_rig(tmp_path / "noise" / "cam", SETTINGS)
    with pytest.raises(CalibrationError, match="calibration image folder not found"):
        calibrate_rig(tmp_path / "nowhere", SETTINGS)
    mixed = tmp_path / "mixed" / "cam"
    _write_images(mixed, [noise[0], cv2.resize(noise[1], (80, 60))])
    with pytest.raises(CalibrationError, match="image size 80x60 differs from the camera's other images"):
        calibrate_rig(tmp_path / "mixed", SETTINGS)


@needs_stereo
@pytest.mark.slow
def test_too_few_images_and_wrong_pattern(tmp_path: Path) -> None:
    root = _stereo_dir(tmp_path)
    for f in [*sorted((root / "left").iterdir())[4:], *sorted((root / "right").iterdir())[5:]]:
        f.unlink()
    with pytest.raises(CalibrationError, match="camera 'left': only 4 usable images"):
        calibrate_rig(root, SETTINGS)
    with pytest.raises(CalibrationError, match="no 10x7 chessboard found"):
        calibrate_rig(root, CalibSettings(pattern=(10, 7), square_mm=25.0))


def test_calibrate_command_refuses_bad_input(tmp_path: Path, cli) -> None:
    r = cli("calibrate", tmp_path / "nowhere", "--out", tmp_path / "rig.json")
    assert isinstance(r.exception, CalibrationError) and str(r.exception) == f"{tmp_path / 'nowhere'}: calibration image folder not found"
    r = cli("calibrate", tmp_path, "--pattern", "nine")
    assert isinstance(r.exception, AsmcheckError) and str(r.exception) == "--pattern 'nine': expected inner corners as COLSxROWS, e.g. 9x6"
    existing = tmp_path / "rig.json"
    existing.write_text("{}")
    r = cli("calibrate", tmp_path, "--out", existing)
    assert isinstance(r.exception, AsmcheckError) and str(r.exception) == f"{existing}: already exists; pass --force to replace it (nothing was overwritten)"
    assert existing.read_text() == "{}"


@pytest.mark.slow
def test_session_in_calibration_mode(calibration_boards: Path, tmp_path: Path) -> None:
    """A SESSION whose cameras see the board in turn, then together, calibrates like the folder."""
    from recorder.config import load_procedure
    from recorder.session import StreamSpec
    from recorder.session_writer import SessionWriter

    rig = load_rig(calibration_boards / "true_rig.json")
    streams = [StreamSpec(c.name, "colour", c.name, c.width, c.height, 30.0, quality=2) for c in rig]
    blank = {c.name: np.full((c.height, c.width, 3), 128, np.uint8) for c in rig}
    frames = []
    for cam in rig:
        for f in sorted((calibration_boards / cam.name).glob("intr_*.png")):
            frames.append({c.name: (cv2.imread(str(f)) if c.name == cam.name else blank[c.name]) for c in rig})
    for f in sorted((calibration_boards / "kinect").glob("sync_*.png")):
        frames.append({c.name: cv2.imread(str(calibration_boards / c.name / f.name)) for c in rig})
    with SessionWriter.create(tmp_path / "s", rig, load_procedure(), streams, mode="calibration") as w:
        for i, views in enumerate(frames):
            for name, img in views.items():
                w.write(name, img, 10**9 + i * 33_333_333)
    result = calibrate_rig(tmp_path / "s", SETTINGS)
    assert result.rig.names == ("kinect", "left", "right")
    for cam in result.rig:
        assert abs(cam.K[0, 0] / rig[cam.name].K[0, 0] - 1) < 0.01
        assert np.linalg.norm(cam.t - rig[cam.name].t) < 0.01


@pytest.mark.slow
def test_calibrate_checks_its_output_first_and_writes_to_the_working_directory(tmp_path: Path, monkeypatch) -> None:
    """--out is tried before any image is read; without --out the rig goes to <DIR name>.json in the working directory
    (the console script's entry point, run in this process from ``tmp_path``)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("COLUMNS", "200")
    (tmp_path / "boards").mkdir()
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = run_main("calibrate", tmp_path / "boards", "--out", blocker / "rig.json")
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith(f"asmcheck: error: {blocker / 'rig.json'}: cannot be written (")
    (tmp_path / "boards.json").write_text("{}")
    r = run_main("calibrate", "boards")
    assert r.returncode == 2 and "boards.json: already exists" in r.stderr, r.stderr
    assert "working directory" in run_main("calibrate", "run", "--help").stdout
