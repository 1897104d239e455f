"""``asmcheck onboard`` and ``tune``: a tiny product from guided simulated recordings to a working check."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from analysis.onboard.station import split
from asmcheck.commands.onboard import parse_budget
from recorder.config import default_procedure_path, load_procedure, procedure_from_dict, procedure_to_toml, read_toml
from recorder.errors import AsmcheckError


def test_split_never_tunes_and_reports_on_one_recording():
    for n in range(5, 21):
        roles = split([Path(f"s{i}") for i in range(n)])
        names = [p for r in roles.values() for p in r]
        assert len(names) == len(set(names)) == n and len(roles["train"]) >= 3 and roles["tune"] and roles["report"]


def test_tuned_values_without_effect_are_put_back(monkeypatch):
    import analysis.onboard.tuning as tuning

    own = tuning.current_values(load_procedure())
    calls = []

    def fake_coverage(caches, procedure_path, values, workers=None):  # only the detection confidence matters, lower is better
        calls.append("hands")
        return [1.0 - values["keypoints.detection_confidence"]]

    def fake_timeline(caches, procedure, values):
        calls.append("stages")
        return [1.0]

    monkeypatch.setattr(tuning, "coverage_scores", fake_coverage)
    monkeypatch.setattr(tuning, "timeline_scores", fake_timeline)
    best = {**own, "keypoints.detection_confidence": 0.2, "smoothing.window": own["smoothing.window"] + 2, "stages.n_stable": own["stages.n_stable"] + 1}
    values, kept, tried = tuning.keep_what_matters([], load_procedure(), None, best, tuning.Score(1.0, 0.8), own, say=lambda _: None)
    assert values == {**own, "keypoints.detection_confidence": 0.2} and kept == tuning.Score(1.0, 0.8)
    assert [k for k, t in tried.items() if t["put_back"]] == ["smoothing.window", "stages.n_stable"]
    with_own = pytest.approx(0.5 * (1 + 1 - own["keypoints.detection_confidence"]))
    assert tried["keypoints.detection_confidence"] == {"tuned": 0.2, "objective_with_own": with_own, "put_back": False}
    assert calls == ["hands", "hands", "stages"]  # one score per setting the best trial changed, only the part it reads


def test_budget():
    assert parse_budget("30m") == 1800 and parse_budget("1h") == 3600 and parse_budget("90") == 90 and parse_budget(None) is None
    with pytest.raises(AsmcheckError, match="--budget 'soon'"):
        parse_budget("soon")


def test_too_few_recordings(cli, tmp_path: Path):
    result = cli("onboard", "--sessions", tmp_path / "a", tmp_path / "b", "--out", tmp_path / "station")
    assert isinstance(result.exception, AsmcheckError) and "expected 5 to 20" in str(result.exception)


def _tiny_procedure(path: Path) -> Path:
    """The default product cut to its first action (2 stages): a template needing no hand share (0.2-scale renders) and
    N_stable 3 (stage 2 lasts a few frame sets at 4 fps). Its stage model starts from the shipped one (two epochs)."""
    data = read_toml(default_procedure_path())
    data["name"] = "tiny two-stage product"
    data["stages"], data["actions"] = data["stages"][:2], data["actions"][:1]
    data["settings"]["score"]["min_hand_share"] = 0.0
    data["settings"]["stages"]["n_stable"] = 3
    path.write_text(procedure_to_toml(procedure_from_dict(data)), encoding="utf-8")
    return path


@pytest.mark.slow
def test_tiny_onboard_end_to_end(cli, tmp_path: Path):
    from recorder.sim.station import SimOptions, simulate_session

    proc_path = _tiny_procedure(tmp_path / "tiny.toml")
    proc = load_procedure(proc_path)
    sessions = [simulate_session(tmp_path / f"r{i}", SimOptions(seed=60 + i, operator=40 + i, scale=0.2, fps=4.0), proc).path for i in range(5)]
    station = tmp_path / "station"
    args = ["onboard", "--sessions", *sessions, "--out", station, "-p", proc_path, "--epochs", "2", "--imgsz", "96", "--stride", "1", "--trials", "2"]
    args += ["--weights", Path(__file__).resolve().parents[1] / "asmcheck" / "models" / "stages" / "model_0.pt"]
    result = cli(*args)
    assert result.exit_code == 0, (result.stdout, result.exception)
    state = json.loads((station / "onboard.json").read_text(encoding="utf-8"))
    assert list(state["phases"]) == ["stages", "tune", "report", "templates", "procedure"]
    assert state["phases"]["tune"]["trials"] == 2
    written = load_procedure(station / "procedure.toml")
    assert Path(written.settings.stages.models) == (station / "stages").resolve() and written.settings.score.model
    tuned = state["phases"]["tune"]["values"]
    assert written.settings.stages.n_stable == tuned["stages.n_stable"]
    from analysis.onboard.tuning import current_values

    own = current_values(proc)
    for key, tried in state["phases"]["tune"]["put_back"].items():  # each setting the best trial changed: put back, or kept because it helps
        assert tried["tuned"] == state["phases"]["tune"]["best_trial"]["values"][key]
        assert tuned[key] == (own[key] if tried["put_back"] else tried["tuned"])
    text = (station / "report.md").read_text(encoding="utf-8")
    assert "| settings.keypoints.detection_confidence |" in text and "reporting recordings" in text
    import optuna

    assert len(optuna.load_study(study_name="asmcheck-tune", storage=f"sqlite:///{station / 'tuning.sqlite3'}").trials) == 2
    again = cli(*args)  # resumes: every phase kept
    assert again.exit_code == 0 and again.stdout.count("kept") == 5
    held_out = Path(state["split"]["report"][0])
    analysed = cli("analyze", held_out, "-p", station / "procedure.toml")  # no --set: the written procedure names everything
    assert analysed.exit_code in (0, 1), (analysed.stdout, analysed.exception)  # a verdict, PASS or FAIL (0.2-scale hands are rarely fused)
    report = json.loads((held_out / "analysis" / "report.json").read_text(encoding="utf-8"))
    assert report["verdict"] in ("pass", "fail") and report["verdict"] == ("pass" if analysed.exit_code == 0 else "fail")


def test_the_trials_stop_while_the_best_trials_scorings_still_fit_the_budget():
    import optuna

    from analysis.onboard.tuning import HAND_KEYS, current_values, stop_in_time

    own = current_values(load_procedure())
    changed = {**own, **{k: own[k] + 0.01 for k in HAND_KEYS}}  # every hand setting changed: 5 scorings to put them back

    def run(best_changes: bool) -> tuple[int, float]:
        now = [0.0]

        def objective(trial) -> float:
            now[0] += 10.0  # every trial takes 10 s
            trial.set_user_attr("values", own if trial.number == 0 else changed)
            x = trial.suggest_float("x", 0.0, 1.0)
            return 2.0 + x if (trial.number == 0) != best_changes else x  # the procedure's own (trial 0) stays best, or is beaten

        study = optuna.create_study(direction="maximize", sampler=optuna.samplers.RandomSampler(seed=0))
        study.optimize(objective, n_trials=50, callbacks=[stop_in_time(0.0, 120.0, own, clock=lambda: now[0])])
        return len(study.trials), now[0]

    # the best is the procedure's own: nothing to score again, the trials go on while one more fits
    assert run(best_changes=False) == (12, 120.0)
    # the best changed all 5 hand settings: after 6 trials, one more and 5 scorings end at 120 s; after 7 they would not
    trials, at = run(best_changes=True)
    assert len(HAND_KEYS) == 5 and trials == 7 and at + 10.0 * len(HAND_KEYS) <= 120.0


def test_trials_that_all_fail_stop_at_the_budget_without_a_best():
    import optuna

    from analysis.onboard.tuning import current_values, stop_in_time

    now = [0.0]

    def objective(trial) -> float:
        now[0] += 10.0
        trial.suggest_float("x", 0.0, 1.0)
        return float("nan")  # optuna marks the trial failed: the study has no best trial

    study = optuna.create_study(direction="maximize", sampler=optuna.samplers.RandomSampler(seed=0))
    study.optimize(objective, n_trials=50, callbacks=[stop_in_time(0.0, 60.0, current_values(load_procedure()), clock=lambda: now[0])])
    assert len(study.trials) == 6 and all(t.state == optuna.trial.TrialState.FAIL for t in study.trials)


def test_a_tuning_whose_trials_all_fail_is_one_clear_error(monkeypatch, tmp_path: Path):
    import analysis.onboard.tuning as tuning

    monkeypatch.setattr(tuning, "caches_for", lambda *args, **kwargs: [])
    nan = float("nan")  # no labelled frame set and no recorded action in the tuning sessions
    monkeypatch.setattr(tuning, "score", lambda *args, **kwargs: (tuning.Score(nan, nan), None))
    with pytest.raises(AsmcheckError, match="none of the 2 trials gave an objective on s0"):
        tuning.tune([Path("s0")], load_procedure(), None, tmp_path / "models", tmp_path / "tuning.sqlite3", trials=2, budget_s=None, say=lambda _: None)


def test_a_hand_setting_whose_scoring_no_longer_fits_keeps_its_tuned_value(monkeypatch):
    import analysis.onboard.tuning as tuning

    own = tuning.current_values(load_procedure())
    now = [0.0]

    def fake_coverage(caches, procedure_path, values, workers=None):  # 10 s a scoring; no setting matters
        now[0] += 10.0
        return [1.0]

    monkeypatch.setattr(tuning, "coverage_scores", fake_coverage)
    monkeypatch.setattr(tuning, "timeline_scores", lambda caches, procedure, values: [1.0])
    best = {**own, **{k: own[k] + 0.01 for k in tuning.HAND_KEYS}, "stages.n_stable": own["stages.n_stable"] + 1}
    said = []
    values, _, tried = tuning.keep_what_matters(
        [], load_procedure(), None, best, tuning.Score(1.0, 1.0), own, said.append, deadline=25.0, scoring_s=10.0, clock=lambda: now[0]
    )  # fmt: skip
    first_two = tuning.HAND_KEYS[:2]  # scored at 0-10 s and 10-20 s; a third would end at 30 s, after the deadline
    assert [k for k, t in tried.items() if t["put_back"]] == [*first_two, "stages.n_stable"]  # a stage setting needs no hand scoring
    for key in tuning.HAND_KEYS[2:]:
        assert tried[key] == {"tuned": best[key], "objective_with_own": None, "put_back": False} and values[key] == best[key]
    assert now[0] == 20.0 and sum("the budget ran out" in line for line in said) == 3
    from analysis.onboard.station import report_text

    tune = {"values": values, "objective": 1.0, "trials": 3, "study": {"name": "s", "storage": "t.sqlite3"}, "put_back": tried}
    tune |= {"defaults": {"values": own, "objective": 0.9}, "best_trial": {"number": 2, "objective": 1.0}}
    text = report_text({"phases": {"tune": {**tune, "seconds": 30.0}}, "split": {"tune": ["r1"]}}, Path("procedure.toml"))
    assert f"settings.{tuning.HAND_KEYS[2]} (not tried: the budget ran out)" in text and f"- put back: settings.{first_two[0]}" in text
