"""Thresholds from good repetitions only: the leave-one-out threshold keeps its false-alarm rate on fresh
correct actions, never drops below the model's floor, and a template of one session falls back to nothing
but the model's calibrated threshold (said so)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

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
    """Five actions whose correct executions score logit-normally (each its own mean, one spread, some near
    saturation): over many templates of k repetitions each, fresh correct actions fail at about ``rate``."""
    rng = np.random.default_rng(3)
    means = np.array([4.0, 2.5, 6.0, 1.0, 3.0])  # similarities about 0.98, 0.92, 0.998, 0.73, 0.95
    sd = 1.2
    templates, fresh = 400, 2000
    failed = np.zeros(len(means))
    for _ in range(templates):
        loo = {a + 1: _sigmoid(rng.normal(mu, sd, k)) for a, mu in enumerate(means)}
        ths = loo_thresholds(loo, rate, floor=0.0)
        th = np.array([ths[a + 1].threshold for a in range(len(means))])
        assert all(ths[a].source == "leave-one-out" for a in ths)
        draws = _sigmoid(rng.normal(means[:, None], sd, (len(means), fresh)))
        failed += (draws < th[:, None]).mean(axis=1)
    far = failed / templates
    # each action's rate within 35% of the target (the spread is pooled over the actions), and the mean within 15%
    assert np.all(np.abs(far - rate) < 0.35 * rate), far
    assert abs(far.mean() - rate) < 0.15 * rate, far.mean()
    # the threshold sits below the repetitions: a plain minimum of three would fail far more often
    assert np.all(th < _sigmoid(means))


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
