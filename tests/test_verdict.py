"""Score and verdict: per-action similarity to the template, the area-visit checks, pass/fail with reasons per deviation."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from test_similarity import _motion

from analysis.verdict.actions import segment_actions
from analysis.verdict.score import score_actions
from analysis.verdict.templates import Template
from analysis.verdict.verdict import check_against_truth, decide, report_lines
from recorder.config import load_procedure

PROC = load_procedure()
N = len(PROC.stages)
RATE = 10.0  # frame sets per second


def forward(ends: list[int]) -> list[dict]:
    """Transitions 1 -> 2 -> ... at the given frame sets."""
    return [{"set_index": e, "confirmed_index": e + 9, "from": k + 1, "to": k + 2, "kind": "forward"} for k, e in enumerate(ends)]


def palm_path(stops: list[tuple[int, tuple[float, float, float]]], T: int) -> np.ndarray:
    """``(T, 3)`` palm positions: holds each position from its frame set on (hand above a bin: 6 cm up)."""
    out = np.full((T, 3), np.nan)
    for (start, where), (nxt, _) in zip(stops, [*stops[1:], (T, None)]):
        out[start:nxt] = where
    return out


def above(area_id: int) -> tuple[float, float, float]:
    c = PROC.area(area_id).center_m
    return (c[0], c[1], c[2] - 0.06)


FIXTURE = (PROC.fixture.center_m[0], PROC.fixture.center_m[1], PROC.fixture.center_m[2] - 0.08)
ENDS = [40, 80, 120, 160, 200]
TIME_S = np.arange(230) / RATE
TIME_NS = (TIME_S * 1e9).astype(np.int64)


def correct_palm() -> np.ndarray:
    stops = [(0, FIXTURE)]
    for k, a in enumerate(PROC.actions):
        start = 0 if k == 0 else ENDS[k - 1]
        stops += [(start + 10, above(a.area)), (start + 20, FIXTURE)]
    return palm_path(stops, 230)


def scores_for(acts: dict, bad: int | None = None) -> dict:
    rows = []
    for act in acts["actions"]:
        ok = act["action"] != bad
        rows.append(
            {
                "action": act["action"],
                "name": act["name"],
                "similarity": 0.9 if ok else 0.2,
                "passed": ok,
                "reason": "" if ok else "similarity 0.20 to the template is below the threshold 0.5",
            }
        )
    return {"actions": rows}


def test_none_passes() -> None:
    acts = segment_actions(PROC, forward(ENDS), correct_palm(), TIME_NS)
    assert acts["flags"] == [] and [a["start_from"] for a in acts["actions"]] == [f"hand entered area {a.area}" for a in PROC.actions]
    report = decide(PROC, forward(ENDS), acts, scores_for(acts), TIME_S)
    assert report["verdict"] == "pass" and report["failures"] == []
    assert report_lines(report) == ["VERDICT: PASS"]


def test_skip_stage_fails_naming_the_action() -> None:
    """Action 3 never done: during 'action 3' the hand fetches part 4 from area 4."""
    stops = [(0, FIXTURE), (10, above(1)), (20, FIXTURE), (50, above(2)), (60, FIXTURE), (90, above(4)), (100, FIXTURE), (130, above(5)), (140, FIXTURE)]
    palm = palm_path(stops, 230)
    transitions = forward([40, 80, 120, 160])  # the stage model followed the parts it saw
    acts = segment_actions(PROC, transitions, palm, TIME_NS)
    report = decide(PROC, transitions, acts, scores_for(acts), TIME_S)
    reasons = [f["reason"] for f in report["failures"]]
    assert report["verdict"] == "fail"
    assert any("action 3" in r and "hand went to area 4" in r and "before area 3" in r for r in reasons), reasons
    assert any("stage 6 never reached" in r for r in reasons)
    check = check_against_truth(report, [{"mode": "skip-stage", "action": 3}])
    assert check["matches"] and check["unexplained"] == [], check
    # the same failures do not explain another deviation
    wrong = check_against_truth(report, [{"mode": "wrong-motion", "action": 3}])
    assert not wrong["matches"] and wrong["explained"] == [] and len(wrong["unexplained"]) == len(reasons)


def test_swap_order_fails_naming_the_actions() -> None:
    """Actions 2 and 3 swapped: part 3 is fetched first."""
    stops = [(0, FIXTURE), (10, above(1)), (20, FIXTURE), (50, above(3)), (60, FIXTURE), (70, above(2)), (78, FIXTURE)]
    stops += [(130, above(4)), (140, FIXTURE), (170, above(5)), (180, FIXTURE)]
    palm = palm_path(stops, 230)
    acts = segment_actions(PROC, forward(ENDS), palm, TIME_NS)
    report = decide(PROC, forward(ENDS), acts, scores_for(acts), TIME_S)
    reasons = [f["reason"] for f in report["failures"]]
    assert report["verdict"] == "fail"
    assert reasons == ["action 2 (insert shaft): hand went to area 3 (action 3's part) before area 2"] or any(
        "action 2" in r and "area 3" in r for r in reasons
    ), reasons
    assert check_against_truth(report, [{"mode": "swap-order", "action": 2}])["matches"]


def test_rework_fails_with_the_backward_step() -> None:
    steps = [(40, 1, 2), (80, 2, 3), (100, 3, 2), (130, 2, 3), (170, 3, 4), (200, 4, 5), (220, 5, 6)]
    transitions = [{"set_index": i, "confirmed_index": i + 9, "from": f, "to": t, "kind": "forward" if t > f else "backward (rework)"} for i, f, t in steps]
    acts = segment_actions(PROC, transitions, None, TIME_NS)
    report = decide(PROC, transitions, acts, scores_for(acts), TIME_S)
    reasons = [f["reason"] for f in report["failures"]]
    assert report["verdict"] == "fail"
    assert "stage went back 3 -> 2 at 10.0 s (rework)" in reasons
    assert any("action 2" in r and "repeated" in r for r in reasons)
    assert check_against_truth(report, [{"mode": "rework", "action": 2}])["matches"]


def test_wrong_motion_fails_on_similarity() -> None:
    acts = segment_actions(PROC, forward(ENDS), correct_palm(), TIME_NS)
    report = decide(PROC, forward(ENDS), acts, scores_for(acts, bad=4), TIME_S)
    assert report["verdict"] == "fail"
    assert [f["reason"] for f in report["failures"]] == ["action 4 (place cover): similarity 0.20 to the template is below the threshold 0.5"]
    assert [a["passed"] for a in report["actions"]] == [True, True, True, False, True]
    assert check_against_truth(report, [{"mode": "wrong-motion", "action": 4}])["matches"]
    assert not check_against_truth(report, [{"mode": "wrong-motion", "action": 2}])["matches"]
    # a correct session that fails does not match its truth; one that passes does
    assert check_against_truth(report, [])["expected"] == "pass" and not check_against_truth(report, [])["matches"]
    passing = decide(PROC, forward(ENDS), acts, scores_for(acts), TIME_S)
    assert check_against_truth(passing, [])["matches"]
    assert not check_against_truth(passing, [{"mode": "wrong-motion", "action": 4}])["matches"]


def test_incomplete_fails_with_the_missing_stage_and_action() -> None:
    transitions = forward(ENDS[:4])
    acts = segment_actions(PROC, transitions, correct_palm(), TIME_NS)
    report = decide(PROC, transitions, acts, scores_for(acts), TIME_S)
    reasons = [f["reason"] for f in report["failures"]]
    assert report["verdict"] == "fail"
    assert "the assembly ended at stage 5 of 6: stage 6 never reached" in reasons and "action 5 never completed" in reasons
    assert check_against_truth(report, [{"mode": "incomplete", "action": 5}])["matches"]


def test_stage_jump_is_a_skip() -> None:
    transitions = [*forward([40, 80]), {"set_index": 120, "confirmed_index": 129, "from": 3, "to": 5, "kind": "forward"}]
    report = decide(PROC, transitions, {"actions": [], "missing": []}, {"actions": []}, TIME_S)
    assert any(f["reason"] == "stage jumped 3 -> 5 at 12.0 s: stage 4 skipped" for f in report["failures"])


def test_score_actions_with_a_trained_model(tmp_path: Path) -> None:
    """A real (small) Siamese model: the template's own motion kind passes, the other kind fails, too little hand is unscored."""
    from analysis.similarity.model import ModelConfig, train

    rng = np.random.default_rng(5)
    train_m = [_motion(k % 2, int(rng.integers(25, 45)), rng) for k in range(40)]
    val_m = [_motion(k % 2, int(rng.integers(25, 45)), rng) for k in range(16)]
    result = train(train_m, val_m, dataclasses.replace(ModelConfig(), epochs=4, pairs_per_epoch=256, d_model=32, ff=64), seed=0)

    class Loaded:  # what load_model returns: .score(motions, pairs)
        def score(self, motions, pairs):
            from analysis.similarity.model import score_pairs

            return score_pairs(result.network, motions, pairs, result.config.normalisation)

    a0, a1, a2 = (_motion(0, 40, rng).joints, _motion(1, 40, rng).joints, _motion(0, 40, rng).joints)
    X = np.concatenate([a0, a1, a2])
    X[85:120] = np.nan  # action 3: the hand fused in 5 of 40 frame sets
    acts = {"actions": [{"action": i + 1, "name": f"a{i + 1}", "start_set": 40 * i, "end_set": 40 * i + 39} for i in range(3)]}
    template = Template(tmp_path, tmp_path, {}, {1: _motion(0, 35, rng).joints, 2: _motion(0, 35, rng).joints, 3: _motion(0, 35, rng).joints})
    # the threshold is a setting; a model this small separates well but sits near 0.5, so use its own validation threshold
    settings = dataclasses.replace(PROC.settings, score=dataclasses.replace(PROC.settings.score, threshold=result.threshold))
    rows = score_actions(dataclasses.replace(PROC, settings=settings), acts, X, template, Loaded())
    assert rows[0]["passed"] and rows[0]["similarity"] >= result.threshold
    assert not rows[1]["passed"] and rows[1]["similarity"] < rows[0]["similarity"] and "below the threshold" in rows[1]["reason"]
    assert rows[2]["similarity"] is None and not rows[2]["passed"] and "hand fused in 12%" in rows[2]["reason"]


@pytest.mark.parametrize("missing_key", ["model", "template"])
def test_score_step_is_skipped_with_a_reason(tmp_path: Path, missing_key: str) -> None:
    from analysis.verdict.score import missing
    from recorder.config import default_procedure_path, procedure_from_dict, read_toml

    data = read_toml(default_procedure_path())
    data["settings"]["stages"]["models"] = str(tmp_path)
    data["templates"]["dir"] = str(tmp_path / "templates")
    if missing_key == "template":
        data["settings"]["score"]["model"] = str(tmp_path)
    reason = missing(procedure_from_dict(data))
    assert reason is not None and (("no similarity model" in reason) if missing_key == "model" else ("no template registered" in reason))
