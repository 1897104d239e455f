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


def test_the_trials_stop_while_the_settings_put_back_still_fit_the_budget():
    import optuna

    from analysis.onboard.tuning import HAND_KEYS, stop_in_time

    now = [0.0]

    def objective(trial) -> float:
        now[0] += 10.0  # every trial takes 10 s
        return trial.suggest_float("x", 0.0, 1.0)

    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    study.optimize(objective, n_trials=50, callbacks=[stop_in_time(0.0, 120.0, len(HAND_KEYS), clock=lambda: now[0])])
    # after 6 trials, one more and a scoring for each of the 5 hand settings end at 120 s; after 7 they would not
    assert len(HAND_KEYS) == 5 and len(study.trials) == 7
    assert now[0] + 10.0 * len(HAND_KEYS) <= 120.0
