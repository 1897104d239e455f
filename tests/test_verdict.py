"""The verdict: pass/fail with one reason per failed check, and whether the failures explain a simulated deviation."""

from __future__ import annotations

from assembly_fakes import ENDS, PROC, REWORK, TIME_NS, TIME_S, correct_palm, forward, scores_for, skip_palm, swap_palm, transitions

from analysis.verdict.actions import segment_actions
from analysis.verdict.verdict import check_against_truth, decide, report_lines


def _report(steps: list[dict], palm, bad: int | None = None) -> dict:
    acts = segment_actions(PROC, steps, palm, TIME_NS)
    return decide(PROC, steps, acts, scores_for(acts, bad), TIME_S)


def _reasons(report: dict) -> list[str]:
    return [f["reason"] for f in report["failures"]]


def test_a_correct_assembly_passes() -> None:
    report = _report(forward(ENDS), correct_palm())
    assert report["verdict"] == "pass" and report["failures"] == []
    assert [a["passed"] for a in report["actions"]] == [True] * 5
    assert report_lines(report) == ["VERDICT: PASS"]
    assert check_against_truth(report, [])["matches"]
    report["damaged"] = [{"stream": "left", "file": "streams/left-000001.mkv", "holds": [15, 29], "lost": [22, 29], "reason": "the file ends early"}]
    assert report_lines(report)[1] == "  given without frames 22..29 of stream 'left': streams/left-000001.mkv is damaged (the file ends early)"


def test_skip_stage_fails_naming_the_action() -> None:
    report = _report(forward([40, 80, 120, 160]), skip_palm())
    reasons = _reasons(report)
    assert report["verdict"] == "fail"
    assert reasons == [
        "the assembly ended at stage 5 of 6: stage 6 never reached",
        "action 5 never completed",
        "action 3 (fit gear): hand went to area 4 (action 4's part) before area 3",
        "action 4 (place cover): hand went to area 5 (action 5's part) before area 4",
    ]
    assert report_lines(report) == ["VERDICT: FAIL (4 reasons)", *(f"  - {r}" for r in reasons)]
    check = check_against_truth(report, [{"mode": "skip-stage", "action": 3}])
    assert check["matches"] and check["unexplained"] == [], check
    # the same failures do not explain another deviation
    wrong = check_against_truth(report, [{"mode": "wrong-motion", "action": 3}])
    assert not wrong["matches"] and wrong["explained"] == [] and len(wrong["unexplained"]) == len(reasons)


def test_swap_order_fails_naming_the_actions() -> None:
    report = _report(forward(ENDS), swap_palm())
    assert report["verdict"] == "fail"
    assert _reasons(report) == ["action 2 (insert shaft): hand went to area 3 (action 3's part) before area 2"]
    assert check_against_truth(report, [{"mode": "swap-order", "action": 2}])["matches"]


def test_rework_fails_with_the_backward_step() -> None:
    report = _report(transitions(REWORK), None)
    assert report["verdict"] == "fail"
    assert _reasons(report) == ["stage went back 3 -> 2 at 10.0 s (rework)", "action 2 (insert shaft): repeated"]
    assert check_against_truth(report, [{"mode": "rework", "action": 2}])["matches"]


def test_wrong_motion_fails_on_similarity() -> None:
    report = _report(forward(ENDS), correct_palm(), bad=4)
    assert report["verdict"] == "fail"
    assert _reasons(report) == ["action 4 (place cover): similarity 0.20 to the template is below the threshold 0.5"]
    assert [a["passed"] for a in report["actions"]] == [True, True, True, False, True]
    assert check_against_truth(report, [{"mode": "wrong-motion", "action": 4}])["matches"]
    assert not check_against_truth(report, [{"mode": "wrong-motion", "action": 2}])["matches"]
    # a correct session that fails does not match its truth; one that passes does not match a deviation
    assert check_against_truth(report, [])["expected"] == "pass" and not check_against_truth(report, [])["matches"]
    passing = _report(forward(ENDS), correct_palm())
    assert not check_against_truth(passing, [{"mode": "wrong-motion", "action": 4}])["matches"]


def test_incomplete_fails_with_the_missing_stage_and_action() -> None:
    report = _report(forward(ENDS[:4]), correct_palm())
    assert report["verdict"] == "fail"
    assert _reasons(report) == ["the assembly ended at stage 5 of 6: stage 6 never reached", "action 5 never completed"]
    assert check_against_truth(report, [{"mode": "incomplete", "action": 5}])["matches"]


def test_stage_jump_is_a_skip() -> None:
    steps = [*forward([40, 80]), {"set_index": 120, "confirmed_index": 129, "from": 3, "to": 5, "kind": "forward"}]
    report = decide(PROC, steps, {"actions": [], "missing": []}, {"actions": []}, TIME_S)
    assert _reasons(report) == ["stage jumped 3 -> 5 at 12.0 s: stage 4 skipped", "the assembly ended at stage 5 of 6: stage 6 never reached"]
