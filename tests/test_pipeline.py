"""The analysis pipeline: the runner's resume logic on one step, every step end to end on the simulated
session and on a real clip, a damaged segment read past and reported, and the fusion benchmark."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import DETECTION, SHARED_DATA, damage_segment, needs_hand_model, run_main, small_rig, small_streams

from analysis.hands.fusion import REASONS
from analysis.hands.keypoints3d import read_keypoints3d
from analysis.pipeline import runner as pipeline
from analysis.pipeline.context import read_damage, record_damage
from analysis.pipeline.runner import STEPS, Step, run_pipeline, step_names
from analysis.pipeline.sync import read_frame_sets
from recorder.config import load_procedure
from recorder.errors import ConfigError, SessionError
from recorder.session import open_session
from recorder.session_writer import SessionWriter
from recorder.video import DamagedSegment

CLIP = SHARED_DATA / "hands" / "stereo_clip"

SYNC = STEPS[:1]  # the runner's behaviour, tested on its first step alone


class Recorder:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def step_started(self, step, reason):
        self.calls.append(("start", step.name, reason))

    def step_progress(self, step, done, total):
        self.calls.append(("progress", step.name, done, total))

    def step_finished(self, step, outcome):
        self.calls.append(("finish", step.name, outcome.status))


def test_sync_step_writes_and_then_skips(session_dir: Path) -> None:
    rec = Recorder()
    out = run_pipeline(session_dir, steps=SYNC, reporter=rec)
    assert [(o.name, o.status) for o in out] == [("sync", "ran")]
    assert ("progress", "sync", 4, 4) in rec.calls
    sets = read_frame_sets(session_dir / "analysis" / "sync.parquet")
    assert len(sets) == 40 and sets.complete.all()
    assert any("40 frame sets" in line for line in out[0].lines)
    again = run_pipeline(session_dir, steps=SYNC)
    assert [(o.name, o.status, o.reason) for o in again] == [("sync", "skipped", "up to date")]


def test_reruns_on_settings_change_from_and_force(session_dir: Path) -> None:
    run_pipeline(session_dir, steps=SYNC)
    assert run_pipeline(session_dir, steps=SYNC, overrides=["settings.sync.tolerance_periods=0.25"])[0].reason == "settings changed"
    assert run_pipeline(session_dir, steps=SYNC, overrides=["settings.sync.tolerance_periods=0.25"])[0].status == "skipped"
    assert run_pipeline(session_dir, steps=SYNC, from_step="sync", overrides=["settings.sync.tolerance_periods=0.25"])[0].reason == "--from sync"
    assert run_pipeline(session_dir, steps=SYNC, force=True)[0].reason == "forced"
    with pytest.raises(ConfigError, match="no such step"):
        run_pipeline(session_dir, steps=SYNC, from_step="stages")


def test_deleted_output_is_rebuilt(session_dir: Path) -> None:
    run_pipeline(session_dir, steps=SYNC)
    (session_dir / "analysis" / "sync.parquet").unlink()
    assert run_pipeline(session_dir, steps=SYNC)[0].reason == "outputs missing"


def test_failed_step_keeps_earlier_output(session_dir: Path, monkeypatch) -> None:
    run_pipeline(session_dir, steps=SYNC)
    target = session_dir / "analysis" / "sync.parquet"
    before = target.read_bytes()

    def broken(ctx):
        ctx.output("sync.parquet").write_bytes(b"half-written")
        raise RuntimeError("disk full")

    steps = [Step(**{**STEPS[0].__dict__, "run": broken})]
    with pytest.raises(RuntimeError, match="disk full"):
        run_pipeline(session_dir, steps=steps, force=True)
    assert target.read_bytes() == before
    assert not list((session_dir / "analysis").glob(".*.incomplete"))


def test_empty_reference_stream_is_an_error(tmp_path: Path) -> None:
    rig = small_rig()
    SessionWriter.create(tmp_path / "empty", rig, load_procedure(), small_streams(rig)).close()
    with pytest.raises(SessionError, match="has no frames"):
        run_pipeline(tmp_path / "empty", steps=SYNC)


def test_step_names() -> None:
    assert pipeline.step_names() == ["sync", "keypoints2d", "depth", "keypoints3d", "smooth", "stages", "actions", "score", "verdict"]


@needs_hand_model
def test_damage_record_per_step(session_dir: Path) -> None:
    session = open_session(session_dir)
    session.analysis_dir.mkdir()
    segment = session_dir / "streams" / "left-000001.mkv"
    record_damage(session, "depth", [DamagedSegment("left", segment, (15, 29), (22, 24), "the file ends early")])
    record_damage(session, "review", [DamagedSegment("left", segment, (15, 29), (22, 29), "the file ends early")])
    assert read_damage(session.analysis_dir) == [
        {"stream": "left", "file": "streams/left-000001.mkv", "holds": [15, 29], "lost": [22, 29], "reason": "the file ends early"}
    ]
    record_damage(session, "depth", [])
    record_damage(session, "review", [])  # a rerun that met none: the record goes
    assert not (session.analysis_dir / "damaged.json").exists() and read_damage(session.analysis_dir) == []


@needs_hand_model
@pytest.mark.slow
# depth is decoded only where it is used (here: the review's point cloud at frame sets 0 and 30), so its damaged segment is the one holding frame 30
@pytest.mark.parametrize(("stream", "how", "segment"), [("left", "random", 1), ("kinect_depth", "random", 2)])
def test_analyze_reads_past_a_damaged_segment(session_dir: Path, stream: str, how: str, segment: int) -> None:
    path = damage_segment(session_dir, stream, how, segment)
    result = run_main("analyze", session_dir)  # the console script's entry point, its stderr and warnings
    assert result.returncode == 0, result.stderr  # no verdict (no stage models): the damage is reported
    assert "Traceback" not in result.stderr
    assert f"{path}: damaged segment" in result.stdout
    reader = "review.build" if stream == "left" else "recorder.session"  # the review logs what its video workers met
    assert f"WARNING {reader}: {path}: damaged segment" in result.stderr
    (damage,) = read_damage(session_dir / "analysis")
    assert (damage["file"], damage["stream"], damage["holds"]) == (f"streams/{path.name}", stream, [15 * segment, min(39, 15 * segment + 14)])
    record = json.loads((session_dir / "analysis" / "damaged.json").read_text())
    assert "review" in record and ("keypoints2d" in record) == (stream == "left")


@pytest.mark.slow
def test_every_step_on_the_simulated_session(analysed_session, tmp_path: Path) -> None:
    session, outcomes = analysed_session.path, analysed_session.outcomes
    assert [o.name for o in outcomes] == step_names()
    assert [(o.name, o.status) for o in outcomes[:5]] == [(name, "ran") for name in step_names()[:5]]
    by = {o.name: o for o in outcomes}
    assert by["stages"].status == "skipped" and by["stages"].reason == "no stage models (settings.stages.models; train them with `asmcheck train stages`)"
    assert [(by[n].status, by[n].reason) for n in ("actions", "score", "verdict")] == [("skipped", "needs the stages step")] * 3
    sets = read_frame_sets(session / "analysis" / "sync.parquet")
    T = len(sets)
    assert open_session(session).frame_count(sets.reference) == T  # one frame set per reference frame
    k = read_keypoints3d(session / "analysis" / "keypoints3d.parquet")
    np.testing.assert_array_equal(k["time_ns"], sets.time_ns)
    assert k["X"].shape == (T, 21, 3) and k["valid"].shape == (T, 21)
    assert set(np.unique(k["reason"])) <= set(REASONS)
    assert np.all(np.isnan(k["X"][~k["valid"]])) and np.all(np.isfinite(k["X"][k["valid"]]))
    assert k["valid"].any()
    copy = tmp_path / "copy"  # a copied session keeps its steps up to date
    shutil.copytree(session, copy)
    again = run_pipeline(copy, overrides=[DETECTION])
    assert all(o.status == "skipped" for o in again)
    assert [o.reason for o in again][:5] == ["up to date"] * 5


@needs_hand_model
@pytest.mark.slow
@pytest.mark.skipif(not CLIP.is_dir(), reason=f"real two-camera clip not found at {CLIP}")
def test_real_clip_import_analyze_export(tmp_path: Path, cli) -> None:
    session = tmp_path / "clip"
    media = CLIP / "media"
    r = cli("import", session, "--video", media / "cam0_test.mp4", "--video", media / "cam1_test.mp4", "--calibration", CLIP / "camera_parameters")
    assert r.exit_code == 0, r.output
    r = cli("analyze", session, "--set", DETECTION)
    assert r.exit_code == 0, r.output
    k = read_keypoints3d(session / "analysis" / "keypoints3d.parquet")
    assert k["valid"][:, 0].mean() >= 0.95
    assert np.nanmedian(k["reproj_px"]) <= 2.0
    csv = tmp_path / "clip.csv"
    r = cli("export", session, "--csv", csv)
    assert r.exit_code == 0, r.output
    lines = csv.read_text().splitlines()
    header = lines[0].split(",")
    assert header[:4] == ["set_index", "time_ns", "wrist_x_m", "wrist_y_m"] and len(header) == 2 + 63
    assert len(lines) == 1 + len(k["X"])  # one row per frame set


@pytest.mark.slow
def test_fusion_benchmark_on_the_simulated_session(station_session: Path) -> None:
    from analysis.hands.fusion_bench import accuracy_table, fusion_lines, prepare, speed

    data = prepare(station_session, 2.0, 0.05, 0)
    rows = accuracy_table(data, bone_weights=(1.0,))
    by = {r["variant"]: r for r in rows}
    assert list(by)[:4] == ["DLT", "DLT + LM", "DLT + LM + depth", "DLT + LM + depth + bone lengths, weight 1"]
    assert by["DLT + LM + depth + bone lengths, weight 1"]["none"][0] < by["DLT + LM + depth"]["none"][0]  # the prior helps on rigid true bones
    result = {"session": str(station_session), "noise_px": 2.0, "missing": 0.05, "accuracy": rows, "speed": speed(data, n_loop=20)}
    assert result["speed"]["max_difference_mm"] < 0.01  # the per-point loop solves the same objective
    lines = fusion_lines(result)
    assert lines[-1].startswith("summary: batched fusion") and any("with the bone-length prior (weight 0.3" in ln for ln in lines)


def test_pipeline_benchmark_lines_put_the_baseline_beside_the_defaults() -> None:
    from analysis.pipeline.pipeline_bench import BASELINE, pipeline_lines, scaling_lines

    def row(name: str, scale: float) -> dict:
        steps = [{"step": "keypoints2d", "seconds": 20.0 * scale, "cpu_s": 38.0 * scale}, {"step": "review", "seconds": 10.0 * scale, "cpu_s": 12.0 * scale}]
        return {
            "variant": name,
            "steps": [*steps, {"step": "score", "skipped": "no template"}],
            "total_s": 30.0 * scale,
            "cpu_s": 50.0 * scale,
            "sets_per_s": 1800 / (30.0 * scale),
            "peak_mb": 900.0,
        }

    r = {"session": "S", "frame_sets": 1800, "fps": 30.0, "duration_s": 60.0, "cpus": 2, "rows": [row("defaults", 1.0), row(BASELINE, 4.0)]}
    lines = pipeline_lines(r)
    assert lines[-2].startswith("pipeline: defaults 2.00x real time (60.0 sets/s), peak 900 MB, previous design 0.50x real time")
    assert lines[-1] == "speed-up over the previous design: 4.00x wall, 4.00x CPU"
    assert any(ln.split()[:3] == ["CPU", "per", "min"] and ln.split()[3] == "50" for ln in lines)
    assert "  where the CPU goes (defaults): keypoints2d 76%, review 24%" in lines
    scaled = [
        {"session": s, "duration_s": d, "wall_s": d, "cpu_s": d * c, "cpu_s_per_min": 60 * c, "peak_mb": m}
        for s, d, c, m in (("a", 30, 1.0, 800), ("b", 60, 1.1, 820))
    ]
    assert scaling_lines({"cpus": 2, "rows": scaled})[-1] == "scaling: CPU s per minute within 10%, peak memory 800..820 MB"
