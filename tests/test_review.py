"""The Rerun review recording: written by the pipeline, read back with Rerun's own reader, served on
loopback and rendered by headless Chromium; written past a damaged segment."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ANY_HAND_SHARE, DETECTION, REPO, damage_segment, needs_hand_model, run_main, write_actions

from analysis.hands.keypoints3d import read_keypoints3d
from analysis.stages.step import read_stages
from recorder.errors import AsmcheckError, SessionError


@pytest.fixture(scope="module")
def analysed(analysed_session, tmp_path_factory) -> Path:
    """The analysed station session, then the stage steps (a tiny stage model) and the review step."""
    from analysis.pipeline.runner import STEPS, run_pipeline
    from analysis.stages.training import train_stage_models
    from recorder.config import load_procedure
    from review.build import STEP

    root = tmp_path_factory.mktemp("review")
    session = root / "s"
    shutil.copytree(analysed_session.path, session)
    train_stage_models([session, session], root / "models", load_procedure(), mode="single", epochs=1, imgsz=64, stride=2, batch=16)
    overrides = [DETECTION, f'settings.stages.models="{root / "models"}"', "settings.review.depth_every=10"]
    outcomes = run_pipeline(session, steps=(*STEPS, STEP), overrides=overrides)
    assert [(o.name, o.status) for o in outcomes] == [
        *((name, "skipped") for name in ("sync", "keypoints2d", "depth", "keypoints3d", "smooth")),  # up to date in the copy
        *((name, "ran") for name in ("stages", "actions")),
        *((name, "skipped") for name in ("score", "verdict")),  # no similarity model here
        ("review", "ran"),
    ]
    return session


def _store(path: Path):
    from rerun.chunk import RrdReader

    return RrdReader(str(path)).stream().collect()


def _column(store, entity: str, component: str, index: str = "frame"):
    table = store.reader(index=index, contents=entity).to_arrow_table()
    return table.column(index).to_numpy(), table.column(f"{entity}:{component}").to_pylist()


@needs_hand_model
@pytest.mark.slow
def test_recording_holds_the_session_and_its_analysis(analysed: Path) -> None:
    from analysis.pipeline.sync import read_frame_sets

    store = _store(analysed / "analysis" / "review.rrd")
    entities = {line.split()[0] for line in store.summary().splitlines() if line.startswith("/")}
    for cam in ("kinect", "left", "right"):
        assert {f"/world/cams/{cam}", f"/world/cams/{cam}/image", f"/world/cams/{cam}/keypoints"} <= entities
    assert {"/world/hand/0", "/world/fixture", "/world/areas/1", "/world/cams/kinect_depth/depth", "/stages/active", "/stages/consensus", "/events"} <= entities
    assert {"/stages/kinect", "/stages/left", "/stages/right"} <= entities

    sets = read_frame_sets(analysed / "analysis" / "sync.parquet")
    T = len(sets)
    # every camera: one frame reference per frame set in which it has a frame
    for cam in ("kinect", "left", "right"):
        frames, refs = _column(store, f"/world/cams/{cam}/image", "VideoFrameReference:timestamp")
        assert len(frames) == int((~np.ma.getmaskarray(sets.frame_index[cam])).sum()) and len(refs) == len(frames)
    # the fused hand equals keypoints3d.parquet, frame set by frame set (NaN joints left out)
    k = read_keypoints3d(analysed / "analysis" / "keypoints3d.parquet")
    frames, positions = _column(store, "/world/hand/0", "Points3D:positions")
    assert frames.tolist() == list(range(T))
    logged = {int(f): np.array(p, float).reshape(-1, 3) for f, p in zip(frames, positions, strict=True)}
    n_valid = 0
    for t in range(T):
        expected = k["X"][t][np.all(np.isfinite(k["X"][t]), axis=1)]
        np.testing.assert_allclose(logged[t], expected, atol=1e-6)
        n_valid += len(expected)
    assert n_valid > 0
    times, _ = _column(store, "/world/hand/0", "Points3D:positions", index="time")  # the same rows on the time timeline
    expected_ns = (sets.time_ns - sets.time_ns[0]).astype("timedelta64[ns]")
    np.testing.assert_array_equal(np.sort(times.astype("timedelta64[ns]")), expected_ns)
    _, ids = _column(store, "/world/hand/0", "Points3D:keypoint_ids")
    assert all(len(i) == len(p) for i, p in zip(ids, positions, strict=True))
    # stage series equal stages.parquet
    table = read_stages(analysed / "analysis" / "stages.parquet")
    frames, values = _column(store, "/stages/active", "Scalars:scalars")
    assert frames.tolist() == table["set_index"].tolist()
    np.testing.assert_array_equal(np.array(values, float).ravel(), table["active"].astype(float))
    frames, values = _column(store, "/stages/kinect", "Scalars:scalars")
    pred = np.asarray(table["pred.kinect"], float)
    np.testing.assert_array_equal(np.array(values, float).ravel(), pred[np.isfinite(pred)])
    # the calibration: the Kinect's pinhole is its K
    static = store.reader(index=None, contents="/world/cams/kinect").to_arrow_table()
    K = np.array(static.column("/world/cams/kinect:Pinhole:image_from_camera").to_pylist()[0], float).reshape(3, 3).T
    from recorder.session import open_session

    np.testing.assert_allclose(K, open_session(analysed).rig()["kinect"].K, rtol=1e-6)
    # the point cloud comes from the Kinect's depth camera: its own pose and image size
    depth_cam = open_session(analysed).depth_camera("kinect_depth")
    static = store.reader(index=None, contents="/world/cams/kinect_depth").to_arrow_table()
    translation = np.array(static.column("/world/cams/kinect_depth:Transform3D:translation").to_pylist()[0], float).reshape(3)
    np.testing.assert_allclose(translation, depth_cam.t, atol=1e-6)
    assert np.linalg.norm(depth_cam.t) > 0.02 and depth_cam.image_size != open_session(analysed).rig()["kinect"].image_size


@needs_hand_model
@pytest.mark.slow
def test_recording_has_the_blueprint_and_the_version_check(analysed: Path, tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    from review.viewer import check_rrd

    rrd = analysed / "analysis" / "review.rrd"
    assert len(RrdReader(str(rrd)).blueprints()) == 1
    assert check_rrd(rrd) == "0.41.0"
    other = tmp_path / "old.rrd"
    data = bytearray(rrd.read_bytes())
    data[5] = 20  # minor version byte: 0.20
    other.write_bytes(bytes(data))
    with pytest.raises(SessionError, match=r"written by Rerun 0\.20\.0, this asmcheck uses rerun-sdk 0\.41"):
        check_rrd(other)
    (tmp_path / "not.rrd").write_text("hello")
    with pytest.raises(SessionError, match="not a Rerun recording"):
        check_rrd(tmp_path / "not.rrd")


@needs_hand_model
@pytest.mark.slow
def test_review_command_saves_and_does_not_overwrite(analysed: Path, tmp_path: Path, cli) -> None:
    from analysis.pipeline.sync import read_frame_sets

    out = tmp_path / "copy.rrd"
    r = cli("review", analysed, "--save", out, "--set", "settings.review.video=jpeg")
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith(f"wrote {out}: ") and out.stat().st_size > 0
    before = out.read_bytes()
    r = cli("review", analysed, "--save", out)
    assert isinstance(r.exception, AsmcheckError) and str(r.exception) == f"{out}: already exists; pass --force to replace it (nothing was overwritten)"
    assert out.read_bytes() == before
    frames, blobs = _column(_store(out), "/world/cams/left/image", "EncodedImage:blob")
    left = ~np.ma.getmaskarray(read_frame_sets(analysed / "analysis" / "sync.parquet").frame_index["left"])
    assert frames.tolist() == [t for t in range(0, len(left), 3) if left[t]]  # JPEG fallback: every 3rd frame set that has a left frame
    assert np.array(blobs[0], np.uint8).ravel()[:2].tolist() == [0xFF, 0xD8]  # JPEG start-of-image
    r = cli("review", tmp_path / "missing")
    assert isinstance(r.exception, SessionError) and str(r.exception).startswith(f"{tmp_path / 'missing'}: ")


def _listening(port: int) -> list[str]:
    out = subprocess.run(["ss", "-ltnH"], capture_output=True, text=True).stdout
    return [line.split()[3] for line in out.splitlines() if line.split()[3].endswith(f":{port}")]


@needs_hand_model
@pytest.mark.slow
@pytest.mark.skipif(shutil.which("ss") is None, reason="`ss` (iproute2) not installed")
def test_serve_binds_loopback_only(analysed: Path) -> None:
    from review.viewer import serve

    server = serve(analysed / "analysis" / "review.rrd")
    try:
        assert server.url.startswith(f"http://127.0.0.1:{server.web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{server.grpc_port}")
        assert _listening(server.web_port) == [f"127.0.0.1:{server.web_port}"]
        assert _listening(server.grpc_port) == [f"127.0.0.1:{server.grpc_port}"]
    finally:
        server.stop()
    assert _listening(server.web_port) == [] and _listening(server.grpc_port) == []


@needs_hand_model
@pytest.mark.slow
@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium not installed (.ci/run installs it)")
def test_web_viewer_renders_in_headless_chromium(analysed: Path, tmp_path: Path) -> None:
    import cv2
    from web_screenshot import screenshot

    from review.viewer import serve

    def colours(image: np.ndarray | None) -> int:
        """Distinct colours (in steps of 8) of a screenshot: a blank or error page has a handful."""
        return 0 if image is None else len(np.unique(image.reshape(-1, 3) // 8, axis=0))

    def rendered(png: bytes) -> bool:
        return colours(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)) > 200

    server = serve(analysed / "analysis" / "review.rrd")
    png = tmp_path / "viewer.png"
    try:
        info = screenshot(server.url, png, wait_s=150, settle_s=60, settled=rendered)  # the first shot that shows the recording, at most 60 s after ready
    finally:
        server.stop()
    assert info["ready"], info
    image = cv2.imread(str(png))
    assert image is not None and image.shape[:2] == (1000, 1600)
    assert colours(image) > 200, "the viewer rendered (almost) nothing"
    keep = Path(REPO / "out" / "test-screenshots")
    keep.mkdir(parents=True, exist_ok=True)
    shutil.copy(png, keep / "review_viewer.png")


def _scores(acts: list[dict], failing: int, threshold: float = 0.5) -> dict:
    """Score rows as the score step writes them: every action similar (0.9) except ``failing`` (0.2)."""
    rows = []
    for a in acts:
        ok = a["action"] != failing
        row = {k: a[k] for k in ("action", "name", "start_set", "end_set")}
        rows.append({**row, "threshold": threshold, "hand_share": 1.0, "similarity": 0.9 if ok else 0.2, "passed": ok, "reason": "" if ok else "below"})
    return {"actions": rows}


def _blueprint_store(rrd: Path):
    from rerun.chunk import RrdReader

    reader = RrdReader(str(rrd))
    return reader.stream(store=reader.blueprints()[0]).collect()


def _blueprint_entities(store, suffix: str) -> list[str]:
    return [line.split()[0] for line in store.summary().splitlines() if line.split()[0].endswith(suffix)]


@needs_hand_model
@pytest.mark.slow
def test_the_review_reads_at_a_glance(analysed: Path, tmp_path: Path) -> None:
    """Read back with Rerun's reader: the verdict and its reasons at their times (structural first), a marker
    at each, similarity bars, per-finger bones, one 2D label per hand and frame set, the template's ghost
    during each action placed at the session's hand, a template tab, and the 3D eye on the work areas."""
    import json

    from analysis.stages.step import read_transitions
    from analysis.verdict.templates import add_template
    from analysis.verdict.verdict import decide
    from recorder.config import load_procedure
    from recorder.session import open_session
    from review.build import align_template, write_review
    from review.skeleton import CHAINS, FINGER_COLOURS
    from review.template_ghost import place_at_start

    proc = load_procedure(overrides=[f'templates.dir="{tmp_path / "templates"}"', ANY_HAND_SHARE])
    template_session, session = tmp_path / "template", tmp_path / "session"
    shutil.copytree(analysed, template_session)
    shutil.copytree(analysed, session)
    k = read_keypoints3d(analysed / "analysis" / "keypoints3d.parquet")
    T = len(k["X"])
    write_actions(template_session, [0, 20, 40, 60, 80, T - 1])
    acts = write_actions(session, [5, 30, 45, 70, 90, T - 3], flags=())
    acts[1]["flags"] = ["repeated"]
    (session / "analysis" / "actions.json").write_text(json.dumps({"actions": acts, "missing": [], "flags": []}))
    template = add_template([template_session], proc)
    scores = _scores(acts, failing=4)
    (session / "analysis" / "scores.json").write_text(json.dumps(scores))
    time_s = np.arange(T) / 5.0
    report = decide(proc, read_transitions(session), {"actions": acts, "missing": []}, scores, time_s)
    (session / "analysis" / "report.json").write_text(json.dumps(report))
    out = tmp_path / "review.rrd"
    summary = write_review(open_session(session), proc, out)
    assert {"template hand", "template kinect video", "verdict", "similarity per action"} <= set(summary.logged)
    store = _store(out)
    frame_time = np.asarray(_column(store, "/world/hand/0", "Points3D:positions")[0])
    assert frame_time.tolist() == list(range(T))

    # the verdict document: the verdict, then every reason with its time, structural (stage, action) first
    (doc,) = store.reader(index=None, contents="/verdict").to_arrow_table().column("/verdict:TextDocument:text").to_pylist()
    doc = doc[0] if isinstance(doc, list) else doc
    assert doc.startswith("# Verdict: FAIL")
    kinds = [f["kind"] for f in report["failures"]]
    assert "similarity" in kinds and "action" in kinds and kinds == sorted(kinds, key=["stage", "action", "similarity"].index)
    times, _ = _column(store, "/world/hand/0", "Points3D:positions", index="time")
    seconds = np.sort(times.astype("timedelta64[ns]").astype(np.int64)) / 1e9
    positions = [doc.index(f["reason"]) for f in report["failures"]]
    assert positions == sorted(positions)
    for f in report["failures"]:
        assert f"| {seconds[f['set_index']]:.1f} s | {f['set_index']} | {f['kind']} | {f['reason']} |" in doc
    # each reason in the reasons log at its own frame set, and a marker on the stage plot there
    frames, texts = _column(store, "/reasons", "TextLog:text")
    assert sorted(frames.tolist()) == sorted(f["set_index"] for f in report["failures"])
    assert {t[0] for t in texts} == {f"{f['kind']}: {f['reason']}" for f in report["failures"]}
    marked, _ = _column(store, "/stages/failures", "Scalars:scalars")
    assert set(marked.tolist()) <= set(frames.tolist()) and len(marked) > 0
    # the similarity per action as bars: passed, failed and the threshold
    bars = {kind: store.reader(index=None, contents=f"/similarity/{kind}").to_arrow_table() for kind in ("passed", "failed", "threshold")}

    def tensor(kind: str, field: str) -> list[float]:
        return np.array(bars[kind].column(f"/similarity/{kind}:BarChart:{field}").to_pylist()[0][0]["buffer"], float).tolist()

    assert tensor("failed", "abscissa") == [4.0] and tensor("failed", "values") == [0.2]
    assert tensor("passed", "abscissa") == [1.0, 2.0, 3.0, 5.0] and tensor("threshold", "values") == [0.5] * 5

    # the fused hand's bones: one strip per finger (and the palm), each finger its own colour
    frames, colours = _column(store, "/world/hand/0/bones", "LineStrips3D:colors")
    _, strips = _column(store, "/world/hand/0/bones", "LineStrips3D:strips")
    finger_rgba = {(r << 24) | (g << 16) | (b << 8) | 255 for r, g, b in FINGER_COLOURS.values()}
    whole = [t for t in range(T) if np.all(np.isfinite(k["X"][t]))]
    by_frame = dict(zip(frames.tolist(), zip(colours, strips, strict=True), strict=True))
    c, st = by_frame[whole[0]]
    assert len(st) == len(CHAINS) and set(c) == finger_rgba and len(set(c)) == len(CHAINS)
    # 2D: unlabelled keypoints, and one labelled box per hand found in the frame set
    kp = np.load(analysed / "analysis" / "keypoints2d.npz")
    for v, cam in enumerate(str(x) for x in kp["views"]):
        static = store.reader(index=None, contents=f"/world/cams/{cam}/keypoints").to_arrow_table()
        assert static.column(f"/world/cams/{cam}/keypoints:Points2D:show_labels").to_pylist() == [[False]]
        frames, labels = _column(store, f"/world/cams/{cam}/hand", "Boxes2D:labels")
        found = np.isfinite(kp["px"][v]).all(axis=-1).any(axis=-1).sum(axis=-1)  # (T,) hands found
        assert all(len(lab) == found[f] for f, lab in zip(frames, labels, strict=True)) and max(map(len, labels)) == 1
    # the template's ghost: only during the session's actions, starting at the session's wrist
    X, _ = align_template(template, acts, T)
    ghost = place_at_start(X, k["X"], acts)
    frames, positions = _column(store, "/world/template/hand", "Points3D:positions")
    positions = dict(zip(frames.tolist(), positions, strict=True))
    shown = {f for f, p in positions.items() if len(p)}
    assert shown == {t for a in acts for t in range(a["start_set"], a["end_set"] + 1) if np.isfinite(ghost[t]).all(axis=-1).any()}
    for a in acts:
        both = [t for t in range(a["start_set"], a["end_set"] + 1) if np.isfinite(k["X"][t, 0]).all() and np.isfinite(ghost[t, 0]).all()]
        if both:
            np.testing.assert_allclose(np.array(positions[both[0]], float).reshape(-1, 3)[0], k["X"][both[0], 0], atol=1e-6)
    assert "/world/template/hand/bones" in {line.split()[0] for line in store.summary().splitlines()}

    # the blueprint: two tabs, the 3D eye on the work areas from the operator's side, the point cloud hidden
    bp = _blueprint_store(out)
    names = set()
    for e in (e for e in _blueprint_entities(bp, "") if e.startswith("/container/")):
        table = bp.reader(index="blueprint", contents=e).to_arrow_table()
        if f"{e}:ContainerBlueprint:display_name" in table.column_names:
            names.update(table.column(f"{e}:ContainerBlueprint:display_name").to_pylist()[0])
    assert {"review", "template beside the session"} <= names
    eyes = _blueprint_entities(bp, "/EyeControls3D")
    assert len(eyes) == 2
    boxes = [proc.fixture, *proc.areas]
    lo = np.min([np.subtract(b.center_m, np.divide(b.size_m, 2)) for b in boxes], axis=0)
    hi = np.max([np.add(b.center_m, np.divide(b.size_m, 2)) for b in boxes], axis=0)
    for e in eyes:
        table = bp.reader(index="blueprint", contents=e).to_arrow_table()
        target = np.array(table.column(f"{e}:EyeControls3D:look_target").to_pylist()[0], float).ravel()
        eye = np.array(table.column(f"{e}:EyeControls3D:position").to_pylist()[0], float).ravel()
        np.testing.assert_allclose(target, (lo + hi) / 2, atol=1e-6)
        assert eye[1] > target[1] and eye[2] < target[2]  # the operator's side (+y), above the table (-z)
    hidden = _blueprint_entities(bp, "/world/cams/kinect_depth/visualizers")
    assert len(hidden) == 1
    assert bp.reader(index="blueprint", contents=hidden[0]).to_arrow_table().column(f"{hidden[0]}:EntityBehavior:visible").to_pylist() == [[False]]
    # the reasons log on the first screen shows each reason's time and frame set: the cells a click moves the timeline by
    (columns,) = _blueprint_entities(bp, "/TextLogColumns")
    view = columns.removesuffix("/TextLogColumns")
    view_table = bp.reader(index="blueprint", contents=view).to_arrow_table()
    assert view_table.column(f"{view}:ViewBlueprint:space_origin").to_pylist() == [["reasons"]]
    assert view_table.column(f"{view}:ViewBlueprint:class_identifier").to_pylist() == [["TextLog"]]
    timelines = bp.reader(index="blueprint", contents=columns).to_arrow_table().column(f"{columns}:TextLogColumns:timeline_columns").to_pylist()
    assert [(c["timeline"], c["visible"]) for c in timelines[0]] == [("time", True), ("frame", True)]


@needs_hand_model
@pytest.mark.slow
def test_review_keeps_the_settings_and_template_it_was_analysed_with(analysed: Path, tmp_path: Path, cli, monkeypatch) -> None:
    """`asmcheck review SESSION` on an analysed session, from another directory and without --set: nothing is
    rebuilt, and the recording keeps its template (the settings come from analysis/procedure.toml)."""
    from analysis.pipeline.runner import ANALYSED_PROCEDURE, run_pipeline
    from analysis.verdict.templates import add_template
    from recorder.config import load_procedure
    from review.build import STEP

    templates = f'templates.dir="{tmp_path / "templates"}"'
    template_session, session = tmp_path / "template", tmp_path / "session"
    shutil.copytree(analysed, template_session)
    shutil.copytree(analysed, session)
    T = len(read_keypoints3d(analysed / "analysis" / "keypoints3d.parquet")["X"])
    write_actions(template_session, [0, 20, 40, 60, 80, T - 1])
    write_actions(session, [5, 30, 45, 70, 90, T - 3])
    add_template([template_session], load_procedure(overrides=[templates, ANY_HAND_SHARE]))
    (outcome,) = run_pipeline(session, steps=(STEP,), overrides=[templates, "settings.review.depth_every=0"])
    assert outcome.status == "ran" and any("template hand" in line for line in outcome.lines), outcome.lines
    recorded = load_procedure(session / "analysis" / ANALYSED_PROCEDURE)
    assert recorded.templates.dir == str(tmp_path / "templates") and recorded.settings.review.depth_every == 0
    rrd = session / "analysis" / "review.rrd"
    before = rrd.stat().st_mtime_ns
    monkeypatch.chdir(tmp_path)  # the working directory's defaults differ (no templates there)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    r = cli("review", session)
    assert isinstance(r.exception, AsmcheckError) and "no display" in str(r.exception), r.output
    assert "settings changed" not in r.output and rrd.stat().st_mtime_ns == before, r.output
    (again,) = run_pipeline(session, steps=(STEP,), overrides=["settings.review.crf=35"])  # an override still applies, on top
    assert again.reason == "settings changed" and any("template hand" in line for line in again.lines)


def test_reasons_are_ordered_structural_first_and_placed() -> None:
    from review.verdict_log import reasons_in_order, verdict_markdown

    report = {
        "verdict": "fail",
        "failures": [
            {"kind": "similarity", "action": 2, "set_index": 12, "reason": "action 2 (b): similarity 0.20"},
            {"kind": "stage", "stage": 3, "set_index": 30, "reason": "stage went back 3 -> 2 at 3.0 s (rework)"},
            {"kind": "action", "action": 5, "set_index": 99, "reason": "action 5 never completed"},
        ],
    }
    rows = reasons_in_order(report, last_set=49)
    assert [r["kind"] for r in rows] == ["stage", "action", "similarity"] and [r["set_index"] for r in rows] == [30, 49, 12]
    text = verdict_markdown(report, rows, np.arange(50) / 10.0, None)
    assert text.splitlines()[0] == "# Verdict: FAIL" and "| 1.2 s | 12 | similarity | action 2 (b): similarity 0.20 |" in text
    assert verdict_markdown({"verdict": "pass"}, [], np.arange(5.0), None).startswith("# Verdict: PASS")
    scores = {
        "actions": [
            {"action": 1, "name": "a", "start_set": 0, "end_set": 10, "similarity": 0.95, "threshold": 0.4, "passed": True,
             "duration_ratio": 1.02, "duration_passed": True},
            {"action": 2, "name": "b", "start_set": 12, "end_set": 20, "similarity": 0.97, "threshold": 0.4, "passed": True,
             "duration_ratio": 0.6, "duration_bound": 0.75, "duration_passed": False},
        ]
    }  # fmt: skip
    table = verdict_markdown(report, rows, np.arange(50) / 10.0, scores).splitlines()
    assert "| 1 a | 0.0–1.0 s | 0.950 | 0.4 | 1.02 | pass |" in table
    assert "| 2 b | 1.2–2.0 s | 0.970 | 0.4 | 0.60 | **FAIL** too quick: under the bound 0.75 |" in table


@pytest.mark.slow
# depth is decoded only for the point cloud's frame sets (0 and 30): its damaged segment is the one holding frame 30
@pytest.mark.parametrize(("stream", "how", "segment", "lost"), [("left", "truncated", 1, "..29"), ("kinect_depth", "random", 2, "30..30")])
def test_review_save_goes_past_a_damaged_segment(session_dir: Path, tmp_path: Path, stream: str, how: str, segment: int, lost: str) -> None:
    path = damage_segment(session_dir, stream, how, segment)
    out = tmp_path / "out.rrd"
    result = run_main("review", session_dir, "--save", out)  # the console script's entry point, its stderr and warnings
    assert result.returncode == 0, result.stderr
    reader = "review.build" if stream == "left" else "recorder.session"  # the review logs what its video workers met
    assert "Traceback" not in result.stderr and f"WARNING {reader}: {path}: damaged segment" in result.stderr
    assert f"  {path}: damaged segment" in result.stdout and f"{lost} of stream '{stream}' unreadable" in result.stdout
    assert out.is_file()


def _asmcheck(*args: str | Path, **popen) -> subprocess.Popen:
    """The real command line in a new process, this tree's code first."""
    env = {**os.environ, "COLUMNS": "200", "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen([sys.executable, "-m", "asmcheck", *map(str, args)], env=env, cwd=REPO, **popen)


@pytest.mark.slow
def test_serve_on_an_address_of_no_interface_is_one_line(session_dir: Path) -> None:
    """Binding is tried locally first: an address this computer lacks fails before anything is sent or written."""
    r = _asmcheck("review", session_dir, "--serve", "--bind", "10.255.255.1", stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, err = r.communicate(timeout=120)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("asmcheck: error: --bind 10.255.255.1: cannot listen on that address (")
    assert not (session_dir / "analysis" / "review.rrd").exists()


@needs_hand_model
@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_serve_stops_the_server_on_sigterm_and_sighup(analysed: Path, tmp_path: Path, signum: int) -> None:
    """SIGTERM or SIGHUP of `review --serve` stops the Rerun server as Ctrl-C does: ports free, no process left, one line.
    The session's recording is up to date (no --set: the settings it was analysed with), so the server starts at once."""
    import psutil

    from review.viewer import free_port

    session = tmp_path / "s"
    shutil.copytree(analysed, session)
    rrd = session / "analysis" / "review.rrd"
    built = rrd.stat().st_mtime_ns
    grpc_port, web_port = free_port(), free_port()
    log, errors = tmp_path / "out.txt", tmp_path / "err.txt"
    with open(log, "w") as out, open(errors, "w") as err_file:
        args = ("review", session, "--serve", "--port", grpc_port, "--web-port", web_port)
        proc = _asmcheck(*args, stdout=out, stderr=err_file)
    deadline = time.monotonic() + 300
    while "open http" not in log.read_text() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert "open http" in log.read_text(), log.read_text()
    children = psutil.Process(proc.pid).children(recursive=True)
    assert children, "no rerun server process"
    proc.send_signal(signum)
    proc.wait(timeout=15)
    err = errors.read_text()
    assert err.strip().splitlines()[-1] == "asmcheck: interrupted" and "Traceback" not in err, (proc.returncode, err)
    _, alive = psutil.wait_procs(children, timeout=5)
    assert alive == []
    for port in (grpc_port, web_port):
        with socket.socket() as s:
            s.bind(("127.0.0.1", port))  # free again
    assert rrd.stat().st_mtime_ns == built  # served as it was, not built again
