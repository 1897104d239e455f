from __future__ import annotations

from pathlib import Path

import pytest

from analysis.pipeline import runner as pipeline
from analysis.pipeline.runner import STEPS, Step, run_pipeline
from analysis.pipeline.sync import read_frame_sets
from recorder.errors import ConfigError, SessionError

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
    from conftest import small_rig, small_streams

    from recorder.config import load_procedure
    from recorder.session_writer import SessionWriter

    rig = small_rig()
    SessionWriter.create(tmp_path / "empty", rig, load_procedure(), small_streams(rig)).close()
    with pytest.raises(SessionError, match="has no frames"):
        run_pipeline(tmp_path / "empty", steps=SYNC)


def test_step_names() -> None:
    assert pipeline.step_names() == ["sync", "keypoints2d", "depth", "keypoints3d", "smooth", "stages", "actions", "score", "verdict"]
