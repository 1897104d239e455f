"""Thresholds from good repetitions only: the leave-one-out threshold keeps its false-alarm rate on fresh
correct actions, never drops below the model's floor, and a template of one session falls back to nothing
but the model's calibrated threshold (said so)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import t as student_t

from analysis.verdict.thresholds import leave_one_out, logit, loo_thresholds


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1 / (1 + np.exp(-x))


def test_leave_one_out_combines_the_other_repetitions() -> None:
    m = np.array([[np.nan, 0.9, 0.5], [0.8, np.nan, 0.2], [0.4, 0.6, np.nan]])
    np.testing.assert_allclose(leave_one_out(m, "median"), [0.7, 0.5, 0.5])
    np.testing.assert_allclose(leave_one_out(m, "max"), [0.9, 0.8, 0.6])
    m[0, 1] = m[0, 2] = m[1, 0] = np.nan  # repetition 0 shares too little time with the others
    np.testing.assert_allclose(leave_one_out(m, "median"), [0.2, 0.5])


@pytest.mark.parametrize(("k", "rate"), [(3, 0.01), (3, 0.05), (8, 0.01)])
def test_the_false_alarm_rate_holds_on_fresh_draws(k: int, rate: float) -> None:
    """Correct executions of five actions score logit-normally (one mean and spread, some near saturation):
    over many templates of k repetitions each, fresh correct actions fail at about ``rate``."""
    rng = np.random.default_rng(3)
    mean, sd, actions = 2.5, 1.5, 5  # similarities about 0.92, from 0.5 to 0.995 within two sd
    templates, fresh = 1000, 2000
    failed = np.zeros(templates)
    for i in range(templates):
        loo = {a + 1: _sigmoid(rng.normal(mean, sd, k)) for a in range(actions)}
        ths = loo_thresholds(loo, rate, floor=0.0)
        assert all(t.source == "leave-one-out" for t in ths.values())
        assert len({t.threshold for t in ths.values()}) == 1  # one bound, pooled over the actions
        failed[i] = (_sigmoid(rng.normal(mean, sd, fresh)) < ths[1].threshold).mean()
    assert abs(failed.mean() - rate) < 0.15 * rate, failed.mean()


def test_actions_that_agree_closer_get_the_same_bound() -> None:
    """Repetitions of one action agreeing at 0.99 say little of how a new operator's action scores against them:
    every action with two or more leave-one-out similarities takes the pooled bound; one with fewer, the floor."""
    loo = {1: np.array([0.902, 0.886, 0.835]), 2: np.array([0.801, 0.581, 0.424]), 4: np.array([0.990, 0.986, 0.986]), 5: np.array([0.9])}
    ths = loo_thresholds(loo, 0.01, floor=0.01)
    x = logit(np.concatenate([loo[1], loo[2], loo[4]]))
    bound = x.mean() - student_t.ppf(0.99, 8) * x.std(ddof=1) * np.sqrt(1 + 1 / 9)
    for a in (1, 2, 4):
        assert ths[a].threshold == pytest.approx(_sigmoid(bound)) and ths[a].source == "leave-one-out"
    assert ths[4].loo == (0.990, 0.986, 0.986)
    assert ths[5].threshold == 0.01 and ths[5].source == "floor"
    assert all(t.threshold == 0.3 and t.source == "floor" for t in loo_thresholds(loo, 0.01, floor=0.3).values())


def test_the_floor_and_a_single_repetition() -> None:
    wide = {1: np.array([0.99, 0.2, 0.9]), 2: np.array([0.95, 0.5, 0.999])}
    ths = loo_thresholds(wide, 0.01, floor=0.05)
    assert all(t.threshold == 0.05 and t.source == "floor" for t in ths.values())
    assert ths[1].loo == (0.99, 0.2, 0.9)
    one = loo_thresholds({1: np.zeros(0), 2: np.zeros(0)}, 0.01, floor=0.3)
    assert all(t.threshold == 0.3 and t.source == "floor" and t.loo == () for t in one.values())
    assert logit(np.array([0.0, 1.0])).tolist() == pytest.approx([-13.8155, 13.8155], abs=1e-3)  # clipped, not infinite


def test_a_template_of_one_session_loads_and_takes_the_models_threshold(tmp_path: Path) -> None:
    """A template folder written before templates had repetitions (one session) loads as one repetition; with
    no leave-one-out possible every action's threshold is the model's calibrated one, and info says so."""
    from analysis.verdict.score import thresholds_for
    from analysis.verdict.templates import load_template, template_dir
    from analysis.verdict.thresholds import describe
    from recorder.config import load_procedure

    model = tmp_path / "model"
    model.mkdir()
    (model / "model.json").write_text(json.dumps({"threshold": 0.31}))
    (model / "calibration.json").write_text(json.dumps({"threshold": 0.007}))
    (model / "model.safetensors").write_bytes(b"weights")
    proc = load_procedure(overrides=[f'templates.dir="{tmp_path / "templates"}"', f'settings.score.model="{model}"'])
    folder = template_dir(proc)
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    acts = [{"action": a.id, "name": a.name, "start_set": 10 * a.id, "end_set": 10 * a.id + 9, "start_ns": 0, "end_ns": 1} for a in proc.actions]
    (folder / "template.json").write_text(json.dumps({"procedure": proc.name, "session": str(tmp_path / "s"), "actions": acts}))
    np.savez(folder / "actions.npz", **{f"action_{a['action']}": rng.normal(size=(10, 21, 3)) for a in acts})
    template = load_template(proc)
    assert len(template.repetitions) == 1 and template.session == tmp_path / "s" and template.thresholds is None
    assert [len(template.action_joints(a.id)) for a in proc.actions] == [1] * len(proc.actions)
    ths, how = thresholds_for(proc, template, None, model)  # one repetition: the model is never asked
    assert {t.threshold for t in ths.values()} == {0.007} and {t.source for t in ths.values()} == {"floor"}
    assert how["floor"] == 0.007 and how["floor_from"] == "calibration.json" and how["repetitions"] == 1
    record = {**how, "actions": {str(a): t.to_json() for a, t in ths.items()}}
    assert "the model's calibrated threshold (one repetition: no leave-one-out possible)" in describe(record)[0]
    # a fixed setting wins over the template's
    fixed = load_procedure(overrides=[f'templates.dir="{tmp_path / "templates"}"', f'settings.score.model="{model}"', "settings.score.threshold=0.2"])
    ths, how = thresholds_for(fixed, template, None, model)
    assert {(t.threshold, t.source) for t in ths.values()} == {(0.2, "setting")} and how["source"] == "settings.score.threshold"


def test_a_damaged_threshold_record_is_one_line(tmp_path: Path) -> None:
    from analysis.verdict.templates import load_template, template_dir
    from recorder.config import load_procedure
    from recorder.errors import AsmcheckError

    proc = load_procedure(overrides=[f'templates.dir="{tmp_path}"'])
    folder = template_dir(proc)
    folder.mkdir(parents=True)
    rep = {"session": "s", "actions": [{"action": 1, "name": "a", "start_set": 0, "end_set": 1, "start_ns": 0, "end_ns": 1}]}
    (folder / "template.json").write_text(json.dumps({"repetitions": [rep], "thresholds": {"actions": {"1": {"threshold": "low"}}}}))
    with pytest.raises(AsmcheckError, match=r"template\.json: not a template written by asmcheck \(ValueError: thresholds of action 1"):
        load_template(proc)
