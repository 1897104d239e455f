"""RGB-D image sequences in, and 3D hand keypoints against a real truth: the rig from labels, the image
import, ``eval keypoints``'s measures, and the per-joint correction that is never scored on its own frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from recorder.errors import AsmcheckError, ConfigError
from tests.conftest import SHARED_DATA

DEXYCB = SHARED_DATA / "hands" / "dexycb_mustard"
needs_dexycb = pytest.mark.skipif(not DEXYCB.is_dir(), reason=f"DexYCB sequence not found at {DEXYCB}")
CAMS = ("932122062010", "839512060362")


def _labels(serial: str, frames: range) -> tuple[np.ndarray, np.ndarray]:
    j3, j2 = [], []
    for t in frames:
        with np.load(DEXYCB / serial / f"labels_{t:06d}.npz", allow_pickle=False) as d:
            j3.append(d["joint_3d"][0].astype(float))
            j2.append(d["joint_2d"][0].astype(float))
    return np.stack(j3), np.stack(j2)


@needs_dexycb
def test_the_rig_follows_exactly_from_the_labels() -> None:
    from analysis.hands.label_rig import fit_label_rig
    from recorder.projection import project

    frames = range(20, 26)
    labels = [_labels(s, frames) for s in CAMS]
    j3 = np.stack([a for a, _ in labels])
    fit = fit_label_rig(list(CAMS), j3, np.stack([b for _, b in labels]), (640, 480), CAMS[0])
    assert np.all(fit.reproj_px < 0.01) and np.all(fit.pose_mm < 0.01)
    assert fit.rig.cameras[0].kind == "rgbd" and 600 < fit.rig.cameras[1].K[0, 0] < 630
    # the second camera's labels, seen from the world camera's joints through the fitted rig
    px = project(fit.rig.cameras[1], j3[0].reshape(-1, 3))
    assert np.nanmax(np.abs(px - labels[1][1].reshape(-1, 2))) < 0.05


def _rig_json(tmp_path: Path) -> Path:
    from analysis.hands.label_rig import fit_label_rig
    from recorder.rig import save_rig

    labels = [_labels(s, range(20, 26)) for s in CAMS]
    fit = fit_label_rig(list(CAMS), np.stack([a for a, _ in labels]), np.stack([b for _, b in labels]), (640, 480), CAMS[0])
    return save_rig(fit.rig, tmp_path / "rig.json")


@needs_dexycb
def test_image_sequences_import_with_registered_depth(tmp_path: Path, cli) -> None:
    from recorder.session import open_session

    rig = _rig_json(tmp_path)
    colour = [f"{DEXYCB / s}/color_00000[0-2].jpg" for s in CAMS]
    depth = f"{DEXYCB / CAMS[0]}/aligned_depth_to_color_00000[0-2].png"
    result = cli("import", tmp_path / "s", "--images", colour[0], "--images", colour[1], "--depth-images", depth, "--calibration", rig, "--fps", "30")
    assert result.exit_code == 0, result.output
    s = open_session(tmp_path / "s")
    spec = s.streams[f"{CAMS[0]}_depth"].spec
    assert (spec.geometry, spec.width, spec.height) == ("registered", 640, 480)
    original = cv2.imread(str(DEXYCB / CAMS[0] / "aligned_depth_to_color_000001.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(s.read_frame(spec.name, 1), original)  # lossless, millimetres kept
    assert np.diff(s.timestamps(CAMS[1]).host_time_ns).tolist() == [33_333_333, 33_333_334]


@needs_dexycb
def test_the_labels_become_the_sessions_truth_for_the_review(tmp_path: Path, cli) -> None:
    """``tools/dex_ycb_to_asmcheck.py --session``: the labels as the world stream's truth rows, each at its
    frame's host time, so that the review's truth layer finds one for every frame set."""
    import importlib.util

    from recorder.session import open_session
    from recorder.sim.truth import truth_json, view_array
    from review.truth_log import truth_rows

    rig = _rig_json(tmp_path)
    colour = [f"{DEXYCB / s}/color_00000[0-2].jpg" for s in CAMS]
    assert cli("import", tmp_path / "s", "--images", colour[0], "--images", colour[1], "--calibration", rig, "--fps", "30").exit_code == 0
    spec = importlib.util.spec_from_file_location("dex_ycb_to_asmcheck", Path(__file__).resolve().parents[1] / "tools" / "dex_ycb_to_asmcheck.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    truth = _labels(CAMS[0], range(3))[0]
    tool.write_session_truth(tmp_path / "s", CAMS[0], truth)
    assert truth_json(tmp_path / "s")["reference_stream"] == CAMS[0]
    np.testing.assert_array_equal(view_array(tmp_path / "s", CAMS[0], "joints3d"), truth)
    host = open_session(tmp_path / "s").timestamps(CAMS[0]).host_time_ns
    assert truth_rows(view_array(tmp_path / "s", CAMS[0], "time_ns"), host).tolist() == [0, 1, 2]
    with pytest.raises(SystemExit, match="has 3 frames, the labels 4"):
        tool.write_session_truth(tmp_path / "s", CAMS[0], np.concatenate([truth, truth[:1]]))


@needs_dexycb
def test_bad_image_sources_are_refused_before_anything_is_written(tmp_path: Path, cli) -> None:
    rig = _rig_json(tmp_path)
    colour = f"{DEXYCB / CAMS[0]}/color_00000[0-2].jpg"
    cases = [
        (["--images", colour, "--calibration", rig, "--fps", "30"], "has 2 cameras but 1 --images sources"),
        (["--images", colour, "--images", f"{tmp_path}/none_*.jpg", "--calibration", rig, "--fps", "30"], "matches no .jpg or .png image"),
        (["--images", colour, "--images", colour, "--depth-images", colour, "--calibration", rig, "--fps", "30"], "must be a 16-bit single-channel PNG"),
        (["--images", colour, "--images", colour, "--calibration", rig], "--images needs --fps"),
    ]
    for i, (args, message) in enumerate(cases):
        result = cli("import", tmp_path / f"s{i}", *args)
        assert isinstance(result.exception, AsmcheckError) and message in str(result.exception), (args, result.output)
        assert not (tmp_path / f"s{i}").exists()


def _hand(T: int, seed: int = 0) -> np.ndarray:
    """``(T, 21, 3)`` a rigid hand moving and turning, metres."""
    rng = np.random.default_rng(seed)
    base = rng.normal(0, 0.04, (21, 3))
    out = np.empty((T, 21, 3))
    for t in range(T):
        a = 0.05 * t
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        out[t] = base @ R.T + [0.01 * t, 0, 0.8]
    return out


def test_the_correction_removes_a_landmark_offset_fixed_to_the_hand() -> None:
    from analysis.hands.joint_correction import apply_correction, cross_fitted, fit_correction, hand_frame

    truth = _hand(40)
    offset = np.random.default_rng(1).normal(0, 0.006, (21, 3))  # hand frame, metres
    fused = truth - np.einsum("tji,kj->tki", hand_frame(truth), offset)
    assert np.linalg.norm(fused - truth, axis=-1).mean() > 0.005
    c = fit_correction(fused, truth)
    assert np.abs(apply_correction(fused, c) - truth).max() < 1e-3
    assert np.abs(cross_fitted(fused, truth, 2) - truth).max() < 1e-3
    # a block whose offset differs is not corrected by its own fit: cross-fitting keeps the difference
    changed = fused.copy()
    changed[:20] += 0.01
    assert np.abs(cross_fitted(changed, truth, 2)[:20] - truth[:20]).max() > 0.005


def test_a_correction_file_is_checked(tmp_path: Path) -> None:
    from analysis.hands.joint_correction import load_correction, save_correction

    good = save_correction(np.full((21, 3), 0.002), tmp_path / "c.json", "test")
    assert np.allclose(load_correction(good), 0.002)
    too_far = '{"joints_m": ' + str([[0.5, 0, 0]] * 21) + "}"
    for text, message in (('{"joints_m": [[1, 2]]}', "expected 21 x 3"), (too_far, "over 50 mm"), ("[]", "JSON object")):
        (tmp_path / "bad.json").write_text(text)
        with pytest.raises(ConfigError, match=message):
            load_correction(tmp_path / "bad.json")


def test_scores_count_a_missing_hand_as_a_miss() -> None:
    from analysis.hands.keypoint_eval import report_lines, score

    truth = _hand(10)
    truth[9] = np.nan  # unlabelled frame
    X = truth + np.array([0.010, 0.0, 0.0])  # 10 mm off everywhere
    X[0] = np.nan  # no hand in one labelled frame
    s = score("fused", X, truth)
    st = s.stats()
    assert s.found_share == pytest.approx(8 / 9) and st["median"] == pytest.approx(10.0)
    assert st["pck20"] == pytest.approx(8 / 9) and st["pck50"] == pytest.approx(8 / 9)
    lines = report_lines([s])
    assert "| fused | 88.9% | 88.9% | 10.0 | 10.0 | 10.0 | 88.9% | 88.9% |" in lines and len(lines) == 5 + 1 + 2 + 21


def test_a_bad_truth_file_is_refused(tmp_path: Path) -> None:
    from analysis.hands.keypoint_eval import load_truth

    np.save(tmp_path / "t.npy", np.zeros((5, 20, 3)))
    with pytest.raises(AsmcheckError, match=r"shape \(T, 21, 3\)"):
        load_truth(tmp_path / "t.npy")
    np.save(tmp_path / "o.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(AsmcheckError, match=r"not a \.npy array"):
        load_truth(tmp_path / "o.npy")
    with pytest.raises(AsmcheckError, match="truth file not found"):
        load_truth(tmp_path / "none.npy")


def test_depth_images_in_the_depth_camera_geometry(tmp_path: Path, cli) -> None:
    from recorder.rig import Camera, Rig, save_rig, with_depth_camera
    from recorder.session import open_session

    colour = Camera("kinect", "rgbd", 64, 48, [[50, 0, 32], [0, 50, 24], [0, 0, 1]], np.zeros(5), np.eye(3), np.zeros(3))
    cam = with_depth_camera(colour, 32, 24, [[25, 0, 16], [0, 25, 12], [0, 0, 1]], np.zeros(5), np.eye(3), [0.03, 0, 0])
    rig = save_rig(Rig((cam,), "kinect"), tmp_path / "rig.json")
    for folder, image in (("c", np.zeros((48, 64, 3), np.uint8)), ("d", np.full((24, 32), 900, np.uint16)), ("w", np.full((48, 64), 900, np.uint16))):
        (tmp_path / folder).mkdir()
        for i in range(3):
            cv2.imwrite(str(tmp_path / folder / f"{i:03d}.png"), image)
    args = ["--images", tmp_path / "c", "--calibration", rig, "--fps", "10", "--depth-geometry", "depth_camera"]
    assert cli("import", tmp_path / "s", *args, "--depth-images", tmp_path / "d").exit_code == 0
    spec = open_session(tmp_path / "s").streams["kinect_depth"].spec
    assert (spec.geometry, spec.width, spec.height) == ("depth_camera", 32, 24)
    result = cli("import", tmp_path / "s2", *args, "--depth-images", tmp_path / "w")  # colour-sized depth is not in the depth camera
    assert isinstance(result.exception, AsmcheckError) and "64x48" in str(result.exception) and not (tmp_path / "s2").exists()
