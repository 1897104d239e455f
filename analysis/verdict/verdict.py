"""Verdict step: pass or fail for the whole assembly (thesis 5.3), with every reason.

A session passes only if the stages went 1 -> N in order (forward one stage at a time, no
backward step, the last stage reached), the actions step found every action once, in order and
done where it should be, every action's similarity to the template passed (an action not
scored, for too little hand data, cannot pass), and no action was done in much less time than the
template's at the operator's pace (the duration check). Each failure names the stage or action and why,
with its ``category`` (:data:`CATEGORIES`), its ``rank`` (structural reasons first, then the
motion, then what was not scored; by time within each), its ``set_index`` (the frame set it
happened at) and ``time_s``, and its ``evidence`` (the stage changes around a jump, the areas
visited and when, the similarity with its threshold, the duration with the template's). Output
``analysis/report.json``; ``asmcheck analyze`` exits 0 on a pass and 1 on a fail. The report lists
the damaged segments the steps read past (``damaged``: file, stream, the frames it holds and those
lost), whose frames the verdict was given without.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from analysis.pipeline.context import StepContext, read_damage, read_output_json
from analysis.pipeline.sync import OUTPUT as SYNC_OUTPUT
from analysis.pipeline.sync import read_frame_sets
from analysis.stages.step import read_transitions
from analysis.stages.timeline import AT_END
from analysis.verdict import actions as actions_step
from analysis.verdict import score as score_step
from recorder.config import Procedure

OUTPUT = "report.json"


#: reasons in the order an engineer reads them: structural (a part missing, the order, rework), then the motion, then what could not be judged
CATEGORIES = ("missing", "order", "rework", "motion", "not scored")


def _at(time_s: np.ndarray, index: int) -> float:
    return float(time_s[min(max(index, 0), len(time_s) - 1)])


def stage_timeline(transitions: list[dict], i: int, time_s: np.ndarray, around: int = 2) -> list[dict]:
    """The stage changes around transition ``i`` (``around`` on either side): ``[{"time_s", "from", "to"}]``, and
    ``"at_end": True`` for one confirmed at the recording's end (:meth:`analysis.stages.timeline.StageFilter.close`)."""
    return [
        {"time_s": round(_at(time_s, tr["set_index"]), 3), "from": tr["from"], "to": tr["to"], **({"at_end": True} if tr.get("at_end") else {})}
        for tr in transitions[max(0, i - around) : i + around + 1]
    ]


def stage_failures(procedure: Procedure, transitions: list[dict], time_s: np.ndarray) -> list[dict]:
    """Failures of the stage sequence: backward steps, skipped stages, the last stage not reached.

    ``time_s`` is the ``(T,)`` time of every frame set, seconds from the first.
    """
    n = len(procedure.stages)
    out = []
    for i, tr in enumerate(transitions):
        at_set = min(int(tr["set_index"]), len(time_s) - 1)
        t = _at(time_s, at_set)
        evidence = {"from": tr["from"], "to": tr["to"], "set_index": tr["set_index"], "timeline": stage_timeline(transitions, i, time_s)}
        at_end = AT_END if tr.get("at_end") else ""
        if tr["to"] < tr["from"]:
            reason = f"stage went back {tr['from']} -> {tr['to']} at {t:.1f} s (rework){at_end}"
            out.append({"kind": "stage", "category": "rework", "stage": tr["from"], "set_index": at_set, "time_s": t, "reason": reason, "evidence": evidence})
        elif tr["to"] > tr["from"] + 1:
            skipped = ", ".join(str(s) for s in range(tr["from"] + 1, tr["to"]))
            reason = f"stage jumped {tr['from']} -> {tr['to']} at {t:.1f} s: stage {skipped} skipped{at_end}"
            row = {"kind": "stage", "category": "missing", "stage": tr["from"] + 1, "set_index": at_set, "time_s": t}
            out.append({**row, "reason": reason, "evidence": evidence})
    final = transitions[-1]["to"] if transitions else 1
    if final != n:
        t = _at(time_s, len(time_s) - 1)
        evidence = {"last_stage": final, "stages": n, "timeline": stage_timeline(transitions, len(transitions) - 1, time_s)}
        reason = f"the assembly ended at stage {final} of {n}: stage {final + 1} never reached"
        row = {"kind": "stage", "category": "missing", "stage": final + 1, "set_index": len(time_s) - 1, "time_s": t}
        out.append({**row, "reason": reason, "evidence": evidence})
    return out


_CHECK_CATEGORY = {"area": "order", "order": "order", "repeated": "rework"}


def action_failures(acts: dict, time_s: np.ndarray) -> list[dict]:
    """Failures found by the actions step (missing, repeated, out of order, wrong area), each with its evidence. A missing
    action whose area the hand went to after its stage was passed over (``late``) is out of order (a swap), not missing."""
    out = []
    done = acts.get("actions", [])
    late = {v["action"]: v for v in acts.get("late", [])}
    for m in acts.get("missing", []):
        evidence = {"completed": [a["action"] for a in done]}
        if m in late:  # the stage went past it, and the hand went to its area afterwards: done late
            v = late[m]
            category, at_set = "order", min(int(v["visited_set"]), len(time_s) - 1)
            evidence |= {"check": "late", "visited_area": v["area"], "during": v["during"], "visited_set": v["visited_set"]}
            evidence["visited_s"] = round(_at(time_s, at_set), 3)
            reason = f"action {m} ({v['name']}): out of order, its stage was passed over and the hand went to area {v['area']} afterwards"
            reason += f", during action {v['during']}"
        else:
            before = [a for a in done if a["action"] < m]
            category, at_set = "missing", min(int(before[-1]["end_set"]), len(time_s) - 1) if before else 0
            reason = f"action {m} never completed"
        row = {"kind": "action", "category": category, "action": m, "set_index": at_set, "time_s": _at(time_s, at_set)}
        out.append({**row, "reason": reason, "evidence": evidence})
    for act in done:
        evidence = act.get("evidence", [])
        for i, flag in enumerate(act.get("flags", [])):
            ev = dict(evidence[i]) if i < len(evidence) else {"check": "repeated" if flag == "repeated" else "order"}
            at = min(int(ev.get("visited_set", act["end_set"])), len(time_s) - 1)
            if ev["check"] == "area":
                ev["visited_s"] = round(_at(time_s, ev["visited_set"]), 3)
                ev["own_s"] = None if ev.get("own_set") is None else round(_at(time_s, ev["own_set"]), 3)
            reason = f"action {act['action']} ({act['name']}): {flag}"
            out.append(
                {
                    "kind": "action",
                    "category": _CHECK_CATEGORY[ev["check"]],
                    "action": act["action"],
                    "set_index": at,
                    "time_s": _at(time_s, at),
                    "reason": reason,
                    "evidence": ev,
                }
            )
    return out


def score_failures(scores: dict, time_s: np.ndarray) -> list[dict]:
    """Actions whose similarity to the template did not pass, those not scored, with the similarity and its
    threshold, and those done too quickly (the duration check), with their duration against the template's."""
    out = []
    for r in scores.get("actions", []):
        where = {"action": r["action"], "set_index": min(int(r["start_set"]), len(time_s) - 1), "time_s": _at(time_s, r["start_set"])}
        span = {"start_s": round(_at(time_s, r["start_set"]), 3), "end_s": round(_at(time_s, r["end_set"]), 3)}
        if not r["passed"]:
            scored = r.get("scored", r.get("similarity") is not None)
            keys = ("similarity", "per_repetition", "threshold", "threshold_source", "hand_share")
            out.append(
                {
                    "kind": "similarity" if scored else "not scored",
                    "category": "motion" if scored else "not scored",
                    **where,
                    "reason": f"action {r['action']} ({r['name']}): {r['reason']}",
                    "evidence": {k: r.get(k) for k in keys} | span,
                }
            )
        if not r.get("duration_passed", True):
            keys = ("duration_s", "template_s", "duration_ratio", "duration_bound")
            out.append(
                {
                    "kind": "duration",
                    "category": "motion",
                    **where,
                    "reason": f"action {r['action']} ({r['name']}): {score_step.duration_reason(r)}",
                    "evidence": {k: r.get(k) for k in keys} | span,
                }
            )
    return out


def rank(failures: list[dict]) -> list[dict]:
    """Failures ordered by :data:`CATEGORIES`, then by time, each given its ``rank`` (1: read first)."""
    ordered = sorted(failures, key=lambda f: (CATEGORIES.index(f["category"]), f["time_s"]))
    return [{**f, "rank": i + 1} for i, f in enumerate(ordered)]


def decide(procedure: Procedure, transitions: list[dict], acts: dict, scores: dict, time_s: np.ndarray) -> dict[str, Any]:
    """The verdict: ``{"verdict": "pass" | "fail", "failures": [...], "actions": [...]}``; failures ranked (:func:`rank`)."""
    failures = rank(stage_failures(procedure, transitions, time_s) + action_failures(acts, time_s) + score_failures(scores, time_s))
    by_action = {r["action"]: r for r in scores.get("actions", [])}
    actions = []
    for act in acts.get("actions", []):
        r = by_action.get(act["action"], {})
        actions.append(
            {
                "action": act["action"],
                "name": act["name"],
                "start_s": float(time_s[act["start_set"]]),
                "end_s": float(time_s[act["end_set"]]),
                "similarity": r.get("similarity"),
                "threshold": r.get("threshold"),
                "scored": bool(r.get("scored", r.get("similarity") is not None)),
                "duration_ratio": r.get("duration_ratio"),
                "duration_passed": bool(r.get("duration_passed", True)),
                "passed": bool(r.get("passed", False)) and r.get("duration_passed", True) and not act.get("flags"),
            }
        )
    return {"verdict": "fail" if failures else "pass", "failures": failures, "actions": actions}


def missing(procedure: Procedure) -> str | None:
    """Why the verdict cannot be given, or ``None``."""
    return score_step.missing(procedure)


def run(ctx: StepContext) -> list[str]:
    """The pipeline step (see the module docstring)."""
    transitions = read_transitions(ctx.session.path)
    acts = actions_step.read_actions(ctx.session.path)
    scores = score_step.read_scores(ctx.session.path)
    t = read_frame_sets(ctx.analysis_dir / SYNC_OUTPUT).time_ns
    report = decide(ctx.procedure, transitions, acts, scores, (t - t[0]) / 1e9)
    report.update(
        session=str(ctx.session.path),
        procedure=ctx.procedure.name,
        template=scores.get("template"),
        complete_recording=ctx.session.complete,
        damaged=read_damage(ctx.analysis_dir),
    )
    ctx.output(OUTPUT).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    ctx.progress(1, 1)
    return report_lines(report)


def report_lines(report: dict) -> list[str]:
    """The verdict for the terminal: one line, then one per failure, then one per damaged segment."""
    n = len(report["failures"])
    lines = [f"VERDICT: {report['verdict'].upper()}" + ("" if report["verdict"] == "pass" else f" ({n} reason{'' if n == 1 else 's'})")]
    lines += [f"  {f['rank']}. {f['time_s']:.1f} s [{f['category']}] {f['reason']}" for f in report["failures"]]
    lines += [
        f"  given without frames {d['lost'][0]}..{d['lost'][1]} of stream {d['stream']!r}: {d['file']} is damaged ({d['reason']})"
        for d in report.get("damaged", [])
    ]
    return lines


def read_report(session_path: Path) -> dict:
    """``analysis/report.json`` of a session."""
    return read_output_json(session_path, OUTPUT, "run `asmcheck analyze` first")


def explains(deviation: dict, failure: dict) -> bool:
    """Whether a verdict ``failure`` is the one a simulator ``deviation`` (``truth.json``) should cause.

    skip-stage (action k never done): a stage jump, stage never reached, or an action check on k or
    a later action (every later part is fetched one action early, the last one never completes); swap-order (k and k+1): an action check on k or k+1;
    rework (action k redone): a backward stage step, or action k repeated; wrong-motion (action k):
    action k's similarity or its duration; incomplete: the last stage never reached or the last action never completed.
    """
    mode, k = deviation.get("mode"), int(deviation.get("action", 0))
    kind, reason = failure.get("kind"), failure.get("reason", "")
    action = failure.get("action")
    if mode == "skip-stage":
        return (kind == "stage" and ("jumped" in reason or "never reached" in reason)) or (kind == "action" and action is not None and action >= k)
    if mode == "swap-order":
        return (kind == "stage" and "jumped" in reason) or (kind == "action" and action is not None and action >= k)
    if mode == "rework":
        return (kind == "stage" and "went back" in reason) or (kind == "action" and action == k and "repeated" in reason)
    if mode == "wrong-motion":
        return kind in ("similarity", "duration") and action == k
    if mode == "incomplete":
        return (kind == "stage" and "never reached" in reason) or (kind == "action" and action == k and "never completed" in reason)
    return False


def deviant_actions(deviation: dict, n_actions: int) -> set[int]:
    """The actions a simulator ``deviation`` is about (the rest of the session's actions are done correctly):
    skip-stage k: k and every later one (their parts are fetched one action early); swap-order k: k and k + 1;
    wrong-motion and rework k: k; incomplete: the last."""
    mode, k = deviation.get("mode"), int(deviation.get("action", 0))
    if mode == "skip-stage":
        return set(range(k, n_actions + 1))
    if mode == "swap-order":
        return {k, k + 1}
    if mode in ("wrong-motion", "rework"):
        return {k}
    if mode == "incomplete":
        return {n_actions}
    return set()


def check_against_truth(report: dict, deviations: list[dict]) -> dict[str, Any]:
    """Compare a verdict with the simulator's truth: ``{"expected", "verdict", "matches", "explained", "unexplained"}``.

    A correct session (no deviation) matches when it passes; a deviating one when it fails with at
    least one reason its deviation explains (:func:`explains`). ``unexplained`` lists the reasons no
    deviation explains (false alarms next to the right reason, or instead of it).
    """
    expected = "fail" if deviations else "pass"
    explained = [f["reason"] for f in report["failures"] if any(explains(d, f) for d in deviations)]
    unexplained = [f["reason"] for f in report["failures"] if f["reason"] not in explained]
    matches = report["verdict"] == expected and (not deviations or bool(explained))
    return {"expected": expected, "verdict": report["verdict"], "matches": matches, "explained": explained, "unexplained": unexplained}
