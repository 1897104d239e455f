"""The verdict suite: its plan is drawn from one seed (the same seed, the same suite), its renders are
deterministic and resume, and `eval verdicts` counts a hand-made set's confusion, detections, false
alarms and reason precision."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from recorder.errors import AsmcheckError
from recorder.sim.motion import DEVIATIONS
from recorder.sim.suite import hit_actions, parse_operators, plan_suite, planned_action, read_manifest, render_suite, write_manifest


def test_the_plan_is_drawn_from_its_seed() -> None:
    from recorder.config import load_procedure

    proc = load_procedure()
    operators = parse_operators("1000-1004,1010")
    assert operators == (1000, 1001, 1002, 1003, 1004, 1010)
    plan = plan_suite(2, 7, operators, proc)
    assert plan == plan_suite(2, 7, operators, proc)
    assert plan != plan_suite(2, 8, operators, proc)
    assert [s.name for s in plan] == [f"{m}-{i:03d}" for m in DEVIATIONS for i in range(2)]
    assert len({s.seed for s in plan}) == len(plan) and {s.operator for s in plan} == set(operators)
    n = len(proc.actions)
    for s in plan:  # the action the deviation hits is the simulator's own plan for that seed, and one the mode can hit
        assert s.action in hit_actions(s.deviation, n) and planned_action(proc, s.seed, s.operator, s.deviation) == s.action
    # the actions a mode can hit are cycled: two wrong-motion sessions hit two different actions
    assert len({s.action for s in plan if s.deviation == "wrong-motion"}) == 2
    with pytest.raises(AsmcheckError, match="--operators '10-x': expected numbers and ranges"):
        parse_operators("10-x")


@pytest.mark.slow
def test_suite_renders_are_deterministic_and_resume(tmp_path: Path) -> None:
    """One tiny session (0.1 scale, 1 frame per second) rendered into two suites: the same truth, timestamps and
    decoded frames (the containers hold their write time); a second run renders nothing."""
    import numpy as np

    from recorder.session import open_session

    plan = plan_suite(1, 5, range(1000, 1010), modes=("wrong-motion",))
    options = {"per_mode": 1, "seed": 5, "scale": 0.1, "fps": 1.0}
    for out in (tmp_path / "a", tmp_path / "b"):
        write_manifest(out, plan, options)
        with ThreadPoolExecutor(1) as pool:
            render_suite(out, plan, 0.1, 1.0, pool)
    a, b = tmp_path / "a" / plan[0].name, tmp_path / "b" / plan[0].name
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    same = [f for f in files if (a / f).read_bytes() == (b / f).read_bytes()]
    assert all(f in same for f in files if f.parts[0] == "ground_truth" or (f.suffix != ".mkv" and f.parts[0] == "streams")), sorted(set(files) - set(same))
    sa, sb = open_session(a), open_session(b)
    for name in sa.streams:
        np.testing.assert_array_equal(sa.timestamps(name).host_time_ns, sb.timestamps(name).host_time_ns)
        for fa, fb in zip(sa.frames(name), sb.frames(name), strict=True):
            np.testing.assert_array_equal(fa, fb)
    truth = json.loads((a / "ground_truth" / "truth.json").read_text())
    assert truth["deviations"][0]["action"] == plan[0].action and truth["operator"]["id"] == plan[0].operator
    said: list[str] = []
    with ThreadPoolExecutor(1) as pool:
        render_suite(tmp_path / "a", plan, 0.1, 1.0, pool, said.append)
    assert said == ["1 of 1 sessions already rendered; rendering 0"]
    assert read_manifest(tmp_path / "a") == (options, plan)
    with pytest.raises(AsmcheckError, match="holds a suite of other options or sessions"):
        write_manifest(tmp_path / "a", plan, {**options, "seed": 6})


def _session(root: Path, name: str, deviation: dict | None, verdict: str, failures: list[dict], actions: list[dict] | None = None) -> None:
    """A hand-made analysed simulated session: the truth's deviation and the report's verdict and failures."""
    (root / name / "ground_truth").mkdir(parents=True)
    (root / name / "analysis").mkdir()
    (root / name / "ground_truth" / "truth.json").write_text(json.dumps({"deviations": [deviation] if deviation else []}))
    if actions is None:
        actions = [{"action": a, "similarity": 0.95, "scored": True} for a in range(1, 6)]
    report = {"verdict": verdict, "failures": [{"rank": i + 1, "time_s": float(i), **f} for i, f in enumerate(failures)], "actions": actions}
    (root / name / "analysis" / "report.json").write_text(json.dumps(report))


def _sim(action: int, value: float) -> dict:
    return {"kind": "similarity", "category": "motion", "action": action, "reason": f"action {action} (x): similarity {value} below"}


def test_eval_verdicts_on_a_hand_made_set(tmp_path: Path, cli) -> None:
    wrong = {"mode": "wrong-motion", "action": 3, "detail": "action 3 done wrong"}
    skip = {"mode": "skip-stage", "action": 2, "detail": "action 2 never done"}
    jump = {"kind": "stage", "category": "missing", "stage": 2, "reason": "stage jumped 1 -> 3 at 4.0 s: stage 2 skipped"}
    _session(tmp_path, "none-000", None, "pass", [])
    _session(tmp_path, "none-001", None, "fail", [_sim(2, 0.01)])  # a false alarm: a correct session failed on action 2
    pace = {1: 0.9, 2: 1.1, 3: 0.6, 4: 1.0, 5: 1.0}  # action 3 also done too quickly
    sims = [{"action": a, "similarity": 0.02 if a == 3 else 0.95, "scored": True, "duration_ratio": q, "duration_passed": q >= 0.75} for a, q in pace.items()]
    _session(tmp_path, "wrong-motion-000", wrong, "fail", [_sim(3, 0.02), _sim(1, 0.03)], sims)  # caught, with one false reason on action 1
    _session(tmp_path, "skip-stage-000", skip, "pass", [])  # missed
    _session(tmp_path, "skip-stage-001", skip, "fail", [jump])  # caught
    (tmp_path / "suite.json").write_text("{}")  # files beside the sessions are not sessions
    result = cli("eval", "verdicts", "--sessions", tmp_path)
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0] == "verdict accuracy: 0.600"  # none-000, wrong-motion-000, skip-stage-001
    assert "    truth PASS        1      1" in lines and "    truth FAIL        1      2" in lines
    assert "    skip-stage        2 sessions  detected 0.500" in lines and "    wrong-motion      1 sessions  detected 1.000" in lines
    assert "    none              2 sessions  passed 0.500" in lines
    # correct actions: 5 + 5 (none), 4 (wrong-motion: all but 3), 1 + 1 (skip-stage 2: action 1 only); false alarms on action 2 and action 1
    assert "  false alarms: 0.125 of 16 correct actions, 0.500 of 2 correct sessions" in lines
    assert "  reason precision: 0.500 of 4 reasons explained by the truth" in lines
    assert "    correct actions     [0, 0, 0, 0, 0, 0, 0, 0, 0, 16]" in lines and "    wrong-motion actions [1, 0, 0, 0, 0, 0, 0, 0, 0, 0]" in lines
    assert "    correct actions      0.900 to 1.100 over 4, 0 under the bound" in lines
    assert "    wrong-motion actions 0.600 to 0.600 over 1, 1 under the bound" in lines
    assert "  wrong verdicts: 2" in lines
    assert "      1. [motion] action 2 (x): similarity 0.01 below (not explained by the truth)" in lines
    data = json.loads(cli("eval", "verdicts", "--sessions", tmp_path, "--json").stdout)
    assert data["verdict_accuracy"] == 0.6 and data["false_alarms_per_correct_session"] == 0.5
    assert [o["session"] for o in data["wrong_verdicts"]] == ["none-001", "skip-stage-000"]
    (tmp_path / "none-000" / "analysis" / "report.json").unlink()
    failed = cli("eval", "verdicts", "--sessions", tmp_path)
    assert isinstance(failed.exception, AsmcheckError) and "analyse the sessions first" in str(failed.exception)
