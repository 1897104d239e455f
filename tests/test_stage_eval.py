"""Evaluating stage models: the summary per view and by transition, group against single compared over
models and sessions, and the stages step and ``asmcheck eval stages`` on a tiny trained model."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import TrainedModels, run_main

from analysis.stages.models import StageModels
from recorder.config import load_procedure


def test_summary_per_view_and_by_transition() -> None:
    from analysis.stages.evaluation import SessionEval, eval_lines, summarise

    truth = np.array([1] * 10 + [2] * 10 + [3] * 10)
    per_view = np.stack([truth, np.where(np.arange(30) < 12, 1, truth), np.full(30, 2)])  # right, 2 frames late, stuck at 2
    active = np.array([1] * 12 + [2] * 18)  # 1->2 dated 2 late, 2->3 never
    transitions = [{"set_index": 12, "confirmed_index": 21, "from": 1, "to": 2, "kind": "forward"}]
    ev = SessionEval(truth, per_view, active, transitions, [(10, 2), (20, 3)], ["kinect", "left", "right"])
    s = summarise([ev, ev], 3)
    assert s["view_accuracy"] == pytest.approx({"kinect": 1.0, "left": 28 / 30, "right": 10 / 30})
    assert s["delays_by_transition"] == {"1->2": [2, 2], "2->3": [None, None]}
    assert s["missed_transitions"] == 2 and s["extra_transitions"] == 0 and s["timeline_accuracy"] == pytest.approx(18 / 30)
    lines = eval_lines("m", s)
    assert "  accuracy per view  kinect 1.000, left 0.933, right 0.333" in lines
    assert any(line.endswith("1->2: +2 +2; 2->3: - -") for line in lines)


def test_timeline_accuracy_on_frame_sets_that_show_a_stage() -> None:
    from analysis.stages.evaluation import SessionEval, eval_lines, summarise
    from recorder.sim.truth import shows_a_stage

    # parts 1, 2 and 4 in place (3 skipped): stage 3 by the leading parts, but no stage of the procedure
    np.testing.assert_array_equal(shows_a_stage(np.array([0, 1, 3, 7, 0b1011, 0b101, 2])), [True, True, True, True, False, False, False])
    truth = np.array([1] * 4 + [2] * 4 + [3] * 4)
    staged = np.array([True] * 8 + [False] * 4)  # the last four frame sets follow a skipped step
    active = np.array([1] * 4 + [2] * 3 + [4] * 5)  # one frame set early, then the nearest stage where none is shown
    ev = SessionEval(truth, np.stack([active]), active, [], [], ["kinect"], staged)
    s = summarise([ev], 4)
    assert s["timeline_accuracy"] == pytest.approx(7 / 12) and s["timeline_accuracy_staged"] == pytest.approx(7 / 8)
    assert s["frame_sets"] == 12 and s["frame_sets_without_stage"] == 4
    line = "  timeline accuracy on the 8 frame sets whose parts in place are a stage of the procedure: 0.875; 4 of 12 show none"
    assert any(x.startswith(line) for x in eval_lines("m", s))
    plain = summarise([SessionEval(truth, np.stack([active]), active, [], [], ["kinect"])], 4)  # no part masks: every frame set counts
    assert plain["timeline_accuracy_staged"] == plain["timeline_accuracy"] and not any("show none" in line for line in eval_lines("m", plain))


def test_modes_compared_over_models_and_sessions() -> None:
    from analysis.stages.evaluation import SessionEval, compare_modes, comparison_lines, recall_and_adjacent, view_confusion

    truth = np.array([1] * 4 + [2] * 4 + [3] * 2)
    per_view = np.ma.array(np.stack([truth, np.where(np.arange(10) == 4, 1, truth)]), mask=np.zeros((2, 10), bool))
    per_view[1, 9] = np.ma.masked  # no image
    conf = view_confusion(SessionEval(truth, per_view, truth, [], [], ["a", "b"]), 3)
    np.testing.assert_array_equal(conf, [[8, 0, 0], [1, 7, 0], [0, 0, 3]])
    recall, adjacent = recall_and_adjacent(conf)
    assert recall == pytest.approx((1 + 7 / 8 + 1) / 3) and adjacent == pytest.approx(1 / 19)
    np.testing.assert_allclose(recall_and_adjacent(np.stack([conf, np.diag([2, 0, 2])]))[0], [recall, 1.0])  # a stage that never occurs is left out

    def model(errors: list[int]) -> np.ndarray:  # (sessions, 3, 3): 100 frames per stage, ``errors`` of stage 2 read as 1
        return np.stack([[[100, 0, 0], [e, 100 - e, 0], [0, 0, 100]] for e in errors])

    better = compare_modes([model([1, 2, 1, 2]), model([2, 1, 2, 1])], [model([10, 12, 11, 9])], draws=500)
    assert better.sessions == 4 and better.draws == 500 and better.group_recall.shape == (2,) and better.single_recall.shape == (1,)
    assert 0 < better.recall_interval[0] < better.recall_interval[1] and better.adjacent_interval[1] < 0
    lines = comparison_lines(better)
    assert lines[0] == "group against single (2 group and 1 single models, per view, each pooled over 4 sessions):"
    assert "group at least as good in 2 of 2 pairs" in lines[1] and "group at least as good in 2 of 2 pairs" in lines[2]
    # one single model as good as the group's best, one far worse: the mean favours the group, the pairs and the interval say how much
    mixed = compare_modes([model([3, 3, 3, 3])], [model([3, 3, 3, 3]), model([20, 20, 20, 20])], draws=500)
    assert "group at least as good in 2 of 2 pairs" in comparison_lines(mixed)[1]
    assert mixed.recall_interval[0] == pytest.approx(0.0) and mixed.recall_interval[1] > 0  # drawing the good single model twice ties
    with pytest.raises(ValueError, match="at least one model of each mode"):
        compare_modes([model([1])], [])
    with pytest.raises(ValueError, match=re.escape("confusion: expected shape (4, 3, 3), got (3, 3, 3)")):
        compare_modes([model([1, 2, 1, 2])], [model([1, 2, 1])])


@pytest.mark.slow
def test_stages_step_and_eval_run(tiny_sessions: list[Path], tiny_single_model: TrainedModels, tmp_path: Path) -> None:
    from analysis.pipeline.runner import STEPS, run_pipeline
    from analysis.stages.evaluation import evaluate_session, summarise
    from analysis.stages.step import read_stages

    proc = load_procedure()
    session = tmp_path / "s"
    shutil.copytree(tiny_sessions[1], session)  # the step writes into it
    steps = [s for s in STEPS if s.name in ("sync", "stages")]
    out = run_pipeline(session, steps=steps, overrides=[f'settings.stages.models="{tiny_single_model.path}"'])
    assert [o.status for o in out] == ["ran", "ran"]
    table = read_stages(session / "analysis" / "stages.parquet")
    assert {"pred.kinect", "conf.left", "consensus", "active"} <= set(table)
    ev = evaluate_session(StageModels(tiny_single_model.path), session, proc, proc.settings.stages)
    np.testing.assert_array_equal(table["active"], ev.active)  # the step (lazy, active cell only) and the evaluation agree
    s = summarise([ev], 6)
    assert 0.0 <= s["timeline_accuracy"] <= 1.0 and np.array(s["confusion"]).sum() > 0
    r = run_main("eval", "stages", "--models", tiny_single_model.path, "--sessions", session)  # the console script's entry point
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    assert out[-1] == f"timeline accuracy: {s['timeline_accuracy']:.3f}" and any(line.startswith("  accuracy per view  kinect ") for line in out)
