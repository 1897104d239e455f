"""``analyze DIR --jobs N``: sessions in parallel processes, each failure isolated and reported."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import foreign_hand_model, needs_hand_model, run_cli, write_session

from analysis.pipeline.batch import analyze_sessions, find_sessions
from recorder.errors import SessionError


def _folder(tmp_path: Path) -> Path:
    root = tmp_path / "sessions"
    for name in ("a", "b"):
        write_session(root / name, n_frames=12)
    bad = write_session(root / "c-bad", n_frames=12)
    (bad / "session.json").write_text('{"schema_version": 1, "sta')
    (root / "notes").mkdir()  # not a session: ignored
    return root


def test_find_sessions(tmp_path: Path) -> None:
    root = _folder(tmp_path)
    assert [p.name for p in find_sessions(root)] == ["a", "b", "c-bad"]
    with pytest.raises(SessionError, match="neither a SESSION"):
        find_sessions(root / "notes")


@needs_hand_model
@pytest.mark.slow
def test_batch_isolates_a_broken_session(tmp_path: Path) -> None:
    root = _folder(tmp_path)
    seen = []
    results = analyze_sessions(find_sessions(root), jobs=2, on_result=seen.append)
    assert sorted(r.session.name for r in seen) == ["a", "b", "c-bad"]
    by = {r.session.name: r for r in results}
    assert [r.session.name for r in results] == ["a", "b", "c-bad"]
    for name in ("a", "b"):
        assert by[name].status == "no verdict", by[name]
        assert by[name].detail == "needs the stages step"
        assert (root / name / "analysis" / "keypoints3d.parquet").exists()
        assert "keypoints2d: done" in by[name].log.read_text()
    assert by["c-bad"].status == "error"
    assert "session.json" in by["c-bad"].detail and "not valid JSON" in by["c-bad"].detail
    # up to date now: a second run skips every step
    again = analyze_sessions(find_sessions(root)[:1])
    assert again[0].status == "no verdict"
    assert "keypoints2d: skipped (up to date)" in again[0].log.read_text()


@needs_hand_model
@pytest.mark.slow
def test_analyze_command_on_a_folder_exit_code_and_lines(tmp_path: Path, cli) -> None:
    root = _folder(tmp_path)
    result = cli("analyze", root, "--jobs", "2")
    assert result.exit_code == 2, result.output
    out = result.stdout
    assert "analysing 3 sessions" in out
    assert "c-bad: error" in out and "not valid JSON" in out
    assert "a: no verdict" in out and "b: no verdict" in out
    assert "3 sessions: 2 no verdict, 1 error" in out
    assert (root / "a" / "analysis" / "review.rrd").exists()


@pytest.mark.slow
def test_user_error_in_a_view_worker_is_that_sessions_line(tmp_path: Path) -> None:
    write_session(tmp_path / "sessions" / "a", n_frames=12)
    model = foreign_hand_model(tmp_path)  # loaded only by the keypoints2d workers of the session's worker
    result = run_cli("analyze", tmp_path / "sessions", "--jobs", "2", "--hand-model", model)
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stdout + result.stderr and "internal error" not in result.stdout
    (line,) = [ln for ln in result.stdout.splitlines() if ln.startswith("a: ")]
    assert line.startswith("a: error") and f"{model}: MediaPipe cannot load this hand landmarker model" in line
