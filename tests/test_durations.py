"""The duration check: an action done in much less time than the template's at the operator's pace fails;
the bound from good repetitions keeps its false-alarm rate on fresh correct actions and never exceeds its cap;
a slower operator is not failed for being slow; the verdict names the action and the truth explains it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from assembly_fakes import ENDS, PROC, TIME_NS, TIME_S, correct_palm, forward, scores_for

from analysis.verdict.actions import segment_actions
from analysis.verdict.durations import DurationBound, check_durations, duration_bound, leave_one_out_ratios, pace_ratios
from analysis.verdict.templates import Repetition, Template
from analysis.verdict.verdict import check_against_truth, decide

SECONDS = np.array([2.0, 2.5, 2.3, 2.1, 3.7])  # a template's five actions


def _template(D: np.ndarray) -> Template:
    """A template whose k repetitions took ``(k, n)`` seconds over n actions (no hand data: durations only)."""
    reps = []
    for row in np.asarray(D, float):
        starts = np.concatenate([[0.0], np.cumsum(row + 1.0)[:-1]])  # a second between actions
        acts = {a + 1: {"start_ns": int(s * 1e9), "end_ns": int((s + d) * 1e9)} for a, (s, d) in enumerate(zip(starts, row, strict=True))}
        reps.append(Repetition(Path("rep"), acts, {}))
    return Template(Path("template"), tuple(reps))


def _acts(seconds: np.ndarray) -> dict:
    starts = np.concatenate([[0.0], np.cumsum(np.asarray(seconds) + 1.0)[:-1]])
    spans = enumerate(zip(starts, seconds, strict=True))
    return {"actions": [{"action": a + 1, "start_ns": int(s * 1e9), "end_ns": int((s + d) * 1e9)} for a, (s, d) in spans]}


def test_pace_ratios_take_out_the_operators_speed() -> None:
    np.testing.assert_allclose(pace_ratios(1.3 * SECONDS, SECONDS), 1.0)
    slow_but_one_quick = 1.3 * SECONDS * np.array([1, 1, 1, 1, 0.6])
    np.testing.assert_allclose(pace_ratios(slow_but_one_quick, SECONDS), [1, 1, 1, 1, 0.6])
    D = np.stack([SECONDS, 1.1 * SECONDS, 0.9 * SECONDS])
    np.testing.assert_allclose(leave_one_out_ratios(D), 1.0)


@pytest.mark.parametrize(("k", "rate"), [(3, 0.01), (5, 0.05)])
def test_the_false_alarm_rate_holds_on_fresh_draws(k: int, rate: float) -> None:
    """Each action's duration varies log-normally around the operator's pace: over many templates of k
    repetitions, fresh correct actions fall under the bound at about ``rate`` (no cap)."""
    rng = np.random.default_rng(5)
    sd, templates, fresh = 0.15, 500, 400
    failed = np.zeros(templates)
    for i in range(templates):
        D = SECONDS * rng.uniform(0.8, 1.25, (k, 1)) * np.exp(rng.normal(0, sd, (k, 5)))
        b = duration_bound(_template(D), rate, cap=1.0)
        assert b.source == "leave-one-out" and len(b.loo) == 5 * k
        sessions = SECONDS * rng.uniform(0.8, 1.25, (fresh, 1)) * np.exp(rng.normal(0, sd, (fresh, 5)))
        failed[i] = (pace_ratios(sessions, np.median(D, axis=0)) < b.bound).mean()
    checked = check_durations(_acts(sessions[0]), _template(D), b)  # the step's own path gives the same ratios
    np.testing.assert_allclose([c["duration_ratio"] for c in checked.values()], pace_ratios(sessions[0], np.median(D, axis=0)), atol=1e-4)
    # the session's own pace (a median of five) and the template's median add a little spread the bound does not model
    assert rate * 0.7 < failed.mean() < rate * 1.6, failed.mean()


def test_the_cap_one_repetition_and_off() -> None:
    regular = _template(np.stack([SECONDS, 1.01 * SECONDS, 0.99 * SECONDS * np.array([1, 1.01, 1, 0.99, 1])]))
    b = duration_bound(regular, 0.01, cap=0.75)
    assert b == DurationBound(0.75, "cap", b.loo) and len(b.loo) == 15  # repetitions this alike would allow almost no spread
    assert duration_bound(_template(SECONDS[None]), 0.01, cap=0.75) == DurationBound(0.75, "cap")
    assert duration_bound(regular, 0.01, cap=0.0).bound == 0.0
    quick = check_durations(_acts(SECONDS * np.array([1, 1, 1, 1, 0.6])), regular, DurationBound(0.0, "off"))
    assert all(c["duration_passed"] for c in quick.values())


def test_a_quick_action_fails_and_a_slow_one_does_not() -> None:
    template = _template(np.stack([SECONDS, 1.1 * SECONDS, 0.9 * SECONDS]))
    b = DurationBound(0.75, "cap")
    checks = check_durations(_acts(1.2 * SECONDS * np.array([1, 1.5, 1, 1, 0.6])), template, b)
    assert [checks[a]["duration_passed"] for a in range(1, 6)] == [True, True, True, True, False]
    assert checks[5]["duration_ratio"] == pytest.approx(0.6) and checks[5]["template_s"] == pytest.approx(3.7)
    assert checks[2]["duration_ratio"] == pytest.approx(1.5)
    # one action alone has no pace to compare with: it passes, unmeasured
    (only,) = check_durations({"actions": _acts(SECONDS)["actions"][:1]}, template, b).values()
    assert only["duration_ratio"] is None and only["duration_passed"]


def test_the_verdict_names_a_quick_action_and_a_wrong_motion_explains_it() -> None:
    acts = segment_actions(PROC, forward(ENDS), correct_palm(), TIME_NS)
    scores = scores_for(acts)
    scores["actions"][4].update(duration_s=2.2, template_s=3.7, duration_ratio=0.62, duration_bound=0.75, duration_passed=False)
    report = decide(PROC, forward(ENDS), acts, scores, TIME_S)
    assert report["verdict"] == "fail"
    (failure,) = report["failures"]
    assert failure["kind"] == "duration" and failure["category"] == "motion" and failure["action"] == 5
    assert failure["reason"] == (
        "action 5 (drive screw): took 2.2 s, 0.62 of the template's 3.7 s at the operator's pace (bound 0.75): part of the action may have been left out"
    )
    assert failure["evidence"]["duration_ratio"] == 0.62
    assert [a["passed"] for a in report["actions"]] == [True, True, True, True, False]
    assert check_against_truth(report, [{"mode": "wrong-motion", "action": 5}])["matches"]
    assert not check_against_truth(report, [{"mode": "rework", "action": 5}])["matches"]
    assert not check_against_truth(report, [])["matches"]


def test_info_shows_the_bound_and_says_when_stored_thresholds_are_stale(tmp_path: Path, cli) -> None:
    """A template whose thresholds were stored for other weights: `asmcheck info` says the score step computes them again."""
    from analysis.verdict.templates import TEMPLATE, slug
    from recorder.config import load_procedure

    folder = tmp_path / slug(load_procedure().name)
    folder.mkdir()
    D = np.stack([SECONDS, 1.1 * SECONDS, 0.9 * SECONDS * np.array([1, 1.3, 1, 0.8, 1])])
    reps = [{"session": f"s{i}", "actions": [{"action": a, "name": f"a{a}", "start_set": 0, "end_set": 2, **t} for a, t in r.actions.items()]}
            for i, r in enumerate(_template(D).repetitions)]  # fmt: skip
    record = {"fingerprint": "other", "floor": 0.1, "repetitions": 3, "false_alarm_rate": 0.01, "combine": "median",
              "actions": {str(a): {"threshold": 0.1, "source": "floor", "loo": [0.9, 0.9, 0.9]} for a in range(1, 6)}}  # fmt: skip
    (folder / TEMPLATE).write_text(json.dumps({"procedure": "p", "repetitions": reps, "thresholds": record}))
    np.savez(folder / "actions.npz", **{f"rep{i}_action_{a}": np.zeros((3, 21, 3)) for i in range(3) for a in range(1, 6)})
    model = Path(__file__).parents[1] / "asmcheck" / "models" / "similarity"
    result = cli("info", "--set", f'templates.dir="{tmp_path}"', "--set", f'settings.score.model="{model}"')
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    (stored,) = [x for x in lines if x.startswith("  thresholds: from 3 good repetitions")]
    assert stored.endswith("stored for other weights or settings: the score step computes them again (`asmcheck template add --force` stores new ones)")
    bound = duration_bound(_template(D), 0.01, 0.75)
    assert bound.source == "leave-one-out" and bound.bound < 0.75
    how = f"from 3 good repetitions at a false-alarm rate of 0.01; their leave-one-out ratios {min(bound.loo):.2f}-{max(bound.loo):.2f}"
    expected = f"an action fails below {bound.bound:.3g} of the template's time at the operator's pace ({how})"
    assert f"  duration check: {expected}" in lines
