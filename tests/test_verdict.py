"""The verdict: pass/fail with one reason per failed check, and whether the failures explain a simulated deviation."""

from __future__ import annotations

from assembly_fakes import ENDS, PROC, REWORK, SWAP_JUMP, TIME_NS, TIME_S, correct_palm, forward, scores_for, skip_palm, swap_jump_palm, swap_palm, transitions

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
        "action 5 never completed",
        "the assembly ended at stage 5 of 6: stage 6 never reached",
        "action 3 (fit gear): hand went to area 4 (action 4's part) before area 3",
        "action 4 (place cover): hand went to area 5 (action 5's part) before area 4",
    ]
    failures = report["failures"]
    assert [(f["rank"], f["category"]) for f in failures] == [(1, "missing"), (2, "missing"), (3, "order"), (4, "order")]
    # action 4 ended at frame set 160: action 5 was due then; the hand went to area 4 during action 3 at frame set 90
    assert failures[0]["time_s"] == 16.0 and failures[0]["evidence"] == {"completed": [1, 2, 3, 4]}
    visit = failures[2]["evidence"]
    assert failures[2]["time_s"] == 9.0 and visit["visited_area"] == 4 and visit["own_area"] == 3 and visit["visited_s"] == 9.0 and visit["own_s"] is None
    assert failures[1]["evidence"]["timeline"][-1] == {"time_s": 16.0, "from": 4, "to": 5}
    assert report_lines(report) == ["VERDICT: FAIL (4 reasons)", *(f"  {f['rank']}. {f['time_s']:.1f} s [{f['category']}] {f['reason']}" for f in failures)]
    check = check_against_truth(report, [{"mode": "skip-stage", "action": 3}])
    assert check["matches"] and check["unexplained"] == [], check
    # the same failures do not explain another deviation
    wrong = check_against_truth(report, [{"mode": "wrong-motion", "action": 3}])
    assert not wrong["matches"] and wrong["explained"] == [] and len(wrong["unexplained"]) == len(reasons)


def test_a_swap_seen_as_a_jump_names_the_swapped_actions_only() -> None:
    report = _report(transitions(SWAP_JUMP), swap_jump_palm())
    assert _reasons(report) == [
        "action 3 never completed",
        "stage jumped 2 -> 4 at 8.0 s: stage 3 skipped",
        "action 2 (insert shaft): out of order, its stage was passed over and the hand went to area 2 afterwards, during action 4",
    ]
    late = report["failures"][2]
    assert late["category"] == "order" and late["time_s"] == 9.0
    assert late["evidence"] == {"completed": [1, 4, 5], "check": "late", "visited_area": 2, "during": 4, "visited_set": 90, "visited_s": 9.0}
    assert [a["passed"] for a in report["actions"]] == [True, True, True]  # actions 4 and 5, done right, are named by no reason
    check = check_against_truth(report, [{"mode": "swap-order", "action": 2}])
    assert check["matches"] and check["unexplained"] == [], check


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
    assert _reasons(report) == ["action 4 (place cover): similarity 0.2 to the template is below the threshold 0.5 (leave-one-out)"]
    (failure,) = report["failures"]
    assert failure["category"] == "motion" and failure["time_s"] == 13.0
    assert failure["evidence"] == {
        "similarity": 0.2, "per_repetition": [0.2, 0.1, 0.3], "threshold": 0.5, "threshold_source": "leave-one-out", "hand_share": 1.0,
        "start_s": 13.0, "end_s": 16.0,
    }  # fmt: skip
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
    assert _reasons(report) == ["action 5 never completed", "the assembly ended at stage 5 of 6: stage 6 never reached"]
    assert check_against_truth(report, [{"mode": "incomplete", "action": 5}])["matches"]


def test_an_unscored_action_is_reported_not_scored_and_ranked_last() -> None:
    acts = segment_actions(PROC, forward(ENDS), correct_palm(), TIME_NS)
    scores = scores_for(acts, bad=2)
    row = scores["actions"][1]
    row.update(
        scored=False, similarity=None, per_repetition=[], hand_share=0.12, reason="not scored: the hand was fused in 12% of the action's frame sets (needs 30%)"
    )
    scores["actions"][3].update(passed=False, similarity=0.2, reason="similarity 0.2 to the template is below the threshold 0.5 (leave-one-out)")
    report = decide(PROC, forward(ENDS), acts, scores, TIME_S)
    assert report["verdict"] == "fail"
    assert [(f["kind"], f["category"], f["action"], f["rank"]) for f in report["failures"]] == [
        ("similarity", "motion", 4, 1),
        ("not scored", "not scored", 2, 2),
    ]
    assert [a["scored"] for a in report["actions"]] == [True, False, True, True, True]
    # not scored is no detection: it explains no wrong motion
    check = check_against_truth(report, [{"mode": "wrong-motion", "action": 2}])
    assert not check["matches"] and len(check["unexplained"]) == 2


def test_stage_jump_is_a_skip() -> None:
    steps = [*forward([40, 80]), {"set_index": 120, "confirmed_index": 129, "from": 3, "to": 5, "kind": "forward"}]
    report = decide(PROC, steps, {"actions": [], "missing": []}, {"actions": []}, TIME_S)
    assert _reasons(report) == ["stage jumped 3 -> 5 at 12.0 s: stage 4 skipped", "the assembly ended at stage 5 of 6: stage 6 never reached"]


def test_a_jump_confirmed_at_the_recordings_end_says_so() -> None:
    from analysis.verdict.verdict import stage_failures

    steps = transitions([(40, 1, 2), (80, 2, 3), (120, 3, 4), (200, 4, 6)])
    steps[-1]["at_end"] = True  # the recording stopped before a full run (analysis.stages.timeline.StageFilter.close)
    failures = stage_failures(PROC, steps, TIME_S)
    assert [f["reason"] for f in failures] == ["stage jumped 4 -> 6 at 20.0 s: stage 5 skipped (confirmed at the recording's end)"]
    assert failures[0]["evidence"]["timeline"][-2:] == [{"time_s": 12.0, "from": 3, "to": 4}, {"time_s": 20.0, "from": 4, "to": 6, "at_end": True}]
