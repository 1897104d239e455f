"""The station simulator: truth consistency, determinism, and one test per deviation mode."""

from __future__ import annotations

import dataclasses
import filecmp
import json
from pathlib import Path

import numpy as np
import pytest

from recorder.projection import project
from recorder.session import open_session
from recorder.sim.hand import HAND_ID
from recorder.sim.motion import DEVIATIONS
from recorder.sim.station import SimOptions, build_simulation, depth_mm_clean, depth_sigma_mm, simulate_session
from recorder.sim.truth import load_truth, truth_dir

TINY = {"scale": 0.05, "fps": 3.0}  # the deviation checks read the truth only: the smallest renders will do


def _options(mode: str) -> SimOptions:
    return SimOptions(seed=10 + DEVIATIONS.index(mode), deviation=mode, **TINY)


@pytest.fixture(scope="module")
def sessions(station_session: Path, tmp_path_factory) -> dict[str, Path]:
    """One session per deviation mode: the shared station session for 'none', tiny ones for the others."""
    root = tmp_path_factory.mktemp("sim")
    return {mode: station_session if mode == "none" else simulate_session(root / mode, _options(mode)).path for mode in DEVIATIONS}


@pytest.mark.slow
def test_session_is_a_real_session(station_session: Path) -> None:
    session = open_session(station_session)
    assert session.complete and list(session.streams) == ["kinect", "kinect_depth", "left", "right"]
    assert session.streams["kinect"].spec.width == 672 and session.streams["left"].spec.width == 358  # 0.35 of 1920 and 1024
    ts = session.timestamps("kinect")
    assert ts.device_valid.all() and not session.timestamps("left").device_valid.any()
    drift = np.diff(ts.device_time_ns.astype(float)) / np.diff(ts.host_time_ns.astype(float))
    assert abs(np.median(drift) - 1 - 80e-6) < 20e-6
    frame = session.read_frame("kinect", 10)
    assert frame.shape == (378, 672, 3) and frame.std() > 5
    prompts = [e for e in session.events() if e["kind"] == "prompt"]
    assert [e["action"] for e in prompts] == [1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 5]  # sent to the area, recording, confirmed ... complete
    assert [e["text"] for e in prompts[1::2]] == ["Recording initiated"] * 5 and prompts[-1]["text"] == "Assembly complete"
    assert [e["stage"] for e in prompts if "stage" in e] == [2, 3, 4, 5, 6]


@pytest.mark.slow
def test_projected_truth_equals_2d_truth(station_session: Path) -> None:
    session = open_session(station_session)
    rig = session.rig()
    truth = load_truth(station_session)
    for name, arrays in truth["arrays"].items():
        j3, j2 = arrays["joints3d"], arrays["joints2d"]
        assert j3.shape == (session.frame_count(name), 21, 3)
        again = project(rig[name], j3.reshape(-1, 3)).reshape(j2.shape)
        assert np.nanmax(np.abs(again - j2)) < 1e-6
        np.testing.assert_array_equal(arrays["time_ns"], session.timestamps(name).host_time_ns)


@pytest.mark.slow
def test_drops_leave_gaps(station_session: Path) -> None:
    """5 % of the frames dropped: each camera has fewer frames than its capture times, the truth only the written ones."""
    session = open_session(station_session)
    truth = load_truth(station_session)
    fps = truth["options"]["fps"]
    for name in ("kinect", "left", "right"):
        n = session.frame_count(name)
        assert len(truth["arrays"][name]["time_ns"]) == n
        gaps = np.diff(session.timestamps(name).host_time_ns) > 1.5e9 / fps
        assert gaps.sum() > 0 and n < truth["duration_s"] * fps


@pytest.mark.slow
def test_depth_is_the_surface_within_the_noise_model(station_session: Path) -> None:
    session = open_session(station_session)
    truth = load_truth(station_session)
    sim = build_simulation(SimOptions(**truth["options"]))
    view = sim.renderer.views["kinect_depth"]  # rendered in the Kinect's depth camera
    assert view.camera.image_size == (session.streams["kinect_depth"].spec.width, session.streams["kinect_depth"].spec.height)
    checked = 0
    for i in range(0, session.frame_count("kinect"), 9):
        layer = sim.renderer.render_depth("kinect_depth", sim.session_time_s(int(truth["arrays"]["kinect"]["time_ns"][i])))
        clean = depth_mm_clean(view, layer)
        measured = session.read_frame("kinect_depth", i).astype(np.float64)
        hand = (layer.obj == HAND_ID) & (measured > 0)
        if hand.sum() < 20:
            continue
        err = np.abs(measured[hand] - clean[hand])
        assert np.mean(err <= 4 * depth_sigma_mm(clean[hand]) + 0.5) > 0.99
        assert abs(np.mean(measured[hand] - clean[hand])) < 1.0
        checked += 1
        valid = measured > 0
        assert 0.5 < valid.mean() < 0.999  # holes exist, but most of the view is measured
    assert checked >= 5


@pytest.mark.slow
def test_hand_covers_visible_joints(station_session: Path) -> None:
    truth = load_truth(station_session)
    sim = build_simulation(SimOptions(**truth["options"]))
    hits = total = 0
    for name in ("kinect", "left", "right"):
        arrays = truth["arrays"][name]
        for i in range(0, len(arrays["time_ns"]), 8):
            layer = sim.renderer.render(name, sim.session_time_s(int(arrays["time_ns"][i]))).layer
            vis = arrays["visible"][i]
            uv = np.rint(arrays["joints2d"][i][vis]).astype(int)
            hits += int(np.sum(layer.obj[uv[:, 1], uv[:, 0]] == HAND_ID))
            total += int(vis.sum())
    assert total > 500
    assert hits / total >= 0.9, hits / total


@pytest.mark.slow
def test_same_seed_same_truth_other_seed_differs(sessions, tmp_path) -> None:
    opts = _options("skip-stage")
    a = sessions["skip-stage"]
    b = simulate_session(tmp_path / "b", opts).path
    c = simulate_session(tmp_path / "c", dataclasses.replace(opts, seed=opts.seed + 100)).path
    files = sorted(p.name for p in truth_dir(a).iterdir())
    assert len(files) > 20
    _match, mismatch, errors = filecmp.cmpfiles(truth_dir(a), truth_dir(b), files, shallow=False)
    assert mismatch == [] and errors == []
    _, differ, _ = filecmp.cmpfiles(truth_dir(a), truth_dir(c), files, shallow=False)
    assert "truth.json" in differ and "kinect.joints2d.npy" in differ
    assert not np.array_equal(open_session(a).read_frame("left", 3), open_session(c).read_frame("left", 3))


def _stage_runs(truth: dict) -> list[int]:
    stages = truth["arrays"]["kinect"]["stage"]
    return [int(s) for i, s in enumerate(stages) if i == 0 or s != stages[i - 1]]


@pytest.mark.slow
def test_none_is_the_full_procedure(sessions) -> None:
    truth = load_truth(sessions["none"])
    assert truth["deviations"] == []
    assert _stage_runs(truth) == [1, 2, 3, 4, 5, 6]
    assert [a["action"] for a in truth["actions"]] == [1, 2, 3, 4, 5] and all(a["completed"] for a in truth["actions"])
    assert any("screw" in a["phases"] for a in truth["actions"] if a["action"] == 5)


@pytest.mark.slow
def test_skip_stage(sessions) -> None:
    truth = load_truth(sessions["skip-stage"])
    (dev,) = truth["deviations"]
    k = dev["action"]
    assert dev["mode"] == "skip-stage" and k not in [a["action"] for a in truth["actions"]]
    assert not np.any(truth["arrays"]["kinect"]["parts"] & (1 << (k - 1)))
    assert max(_stage_runs(truth)) == k


@pytest.mark.slow
def test_swap_order(sessions) -> None:
    truth = load_truth(sessions["swap-order"])
    (dev,) = truth["deviations"]
    k = dev["action"]
    order = [a["action"] for a in truth["actions"]]
    assert order.index(k + 1) < order.index(k)
    assert _stage_runs(truth) == [s for s in range(1, 7) if s != k + 1]


@pytest.mark.slow
def test_wrong_motion(sessions) -> None:
    truth = load_truth(sessions["wrong-motion"])
    (dev,) = truth["deviations"]
    k = dev["action"]
    phases = next(a["phases"] for a in truth["actions"] if a["action"] == k)
    assert "detour" in phases or ("screw" not in phases and k == 5)
    assert _stage_runs(truth) == [1, 2, 3, 4, 5, 6]


@pytest.mark.slow
def test_incomplete(sessions) -> None:
    truth = load_truth(sessions["incomplete"])
    (dev,) = truth["deviations"]
    assert dev["mode"] == "incomplete"
    last = truth["actions"][-1]
    assert last["action"] == 5 and not last["completed"]
    assert _stage_runs(truth) == [1, 2, 3, 4, 5]


@pytest.mark.slow
def test_rework(sessions) -> None:
    truth = load_truth(sessions["rework"])
    (dev,) = truth["deviations"]
    k = dev["action"]
    runs = _stage_runs(truth)
    assert runs == [*[1, 2, 3, 4, 5, 6][:k], k + 1, k, *list(range(k + 1, 7))]
    assert [a["kind"] for a in truth["actions"]].count("remove") == 1
    assert any(c["stage"] == k for c in truth["stage_changes"][k + 1 :])


def test_a_guided_session_ends_when_the_recorder_would_stop() -> None:
    """The recorder stops STOP_DELAY_S after "Assembly complete"; a simulated session records as long, so the last stage shows."""
    from recorder.config import load_procedure
    from recorder.guidance import ASSEMBLY_COMPLETE
    from recorder.record_options import STOP_DELAY_S
    from recorder.sim.guided import guided_prompts

    procedure = load_procedure()
    for mode in ("none", "rework", "skip-stage"):
        sim = build_simulation(SimOptions(seed=3, deviation=mode, **TINY), procedure)
        done = [t for t, text, _ in guided_prompts(procedure, sim.timeline, np.random.default_rng([3, 9])) if text == ASSEMBLY_COMPLETE]
        if mode == "skip-stage":  # one confirmation short: never complete, so it ends with the operator's work
            assert not done and sim.timeline.segments[-1].duration <= 0.6  # the operator's own rest, nothing added
        else:
            assert sim.timeline.duration == pytest.approx(done[0] + STOP_DELAY_S)
    fixed = build_simulation(SimOptions(seed=3, duration_s=40.0, **TINY), procedure)
    assert fixed.timeline.duration == pytest.approx(40.0)  # --duration wins


def test_bad_options_are_user_errors(tmp_path) -> None:
    from recorder.errors import AsmcheckError

    with pytest.raises(AsmcheckError, match="--deviation"):
        SimOptions(deviation="sideways")
    with pytest.raises(AsmcheckError, match="too short"):
        simulate_session(tmp_path / "x", SimOptions(duration_s=3.0, scale=0.1))
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_calibration_renders_match_their_truth(calibration_boards: Path) -> None:
    """The board's corners found by OpenCV in the renders of the first two captures lie on the true corners."""
    import cv2

    from recorder.rig import load_rig

    rig = load_rig(calibration_boards / "true_rig.json")
    truth = json.loads((calibration_boards / "truth.json").read_text())
    assert rig["kinect"].width == 960 and len(truth["images"]) == 14 * 3 * 2  # per capture and camera: one intrinsics image, one pose
    first = [rec for rec in truth["images"] if rec["index"] < 2]
    planned = [rec for rec in first if rec["planned_visible"]]
    assert len(planned) == 3 * 2 + 2 * 2  # each camera's own intrinsics images; each pose faces the Kinect and one webcam
    found = 0
    for rec in first:
        img = cv2.imread(str(calibration_boards / rec["file"]), cv2.IMREAD_GRAYSCALE)
        assert img.shape == (rig[rec["camera"]].height, rig[rec["camera"]].width)
        if not rec["planned_visible"] or rec["blurred"]:
            continue
        ok, corners = cv2.findChessboardCorners(img, (9, 6))
        if not ok:
            continue
        corners = cv2.cornerSubPix(img, corners, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3)).reshape(-1, 2)
        true_px = np.array(rec["corners_px"])
        if np.linalg.norm(corners[0] - true_px[0]) > np.linalg.norm(corners[0] - true_px[-1]):
            corners = corners[::-1]  # a symmetric board may be found from either end
        assert np.median(np.linalg.norm(corners - true_px, axis=1)) < 0.5
        found += 1
    assert found >= sum(not rec["blurred"] for rec in planned) - 1


def test_truth_deviations_reads_only_the_truth_json(tmp_path: Path) -> None:
    from recorder.errors import AsmcheckError
    from recorder.sim.truth import truth_deviations, truth_path, wrong_motion_actions

    assert truth_deviations(tmp_path) == [] and wrong_motion_actions(tmp_path) == set()  # a real recording
    path = truth_path(tmp_path)
    path.parent.mkdir()
    path.write_text('{"deviations": [{"mode": "wrong-motion", "action": 3}, {"mode": "rework", "action": 2}]}')
    assert wrong_motion_actions(tmp_path) == {3} and len(truth_deviations(tmp_path)) == 2
    path.write_text('{"deviations": [')
    with pytest.raises(AsmcheckError, match=r"truth\.json: not valid JSON"):
        truth_deviations(tmp_path)
