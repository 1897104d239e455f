"""Verdicts measured against the simulator's truth on a suite of analysed sessions (``asmcheck eval verdicts``).

Per session the verdict (``analysis/report.json``) is set against its truth (``ground_truth/truth.json``):

- the session confusion: truth pass (no deviation) or fail, against the verdict;
- per deviation mode, the share of its sessions *detected*: failed with at least one reason the
  deviation explains (:func:`~analysis.verdict.verdict.explains`);
- false alarms: a *correct action* is one the session's deviation is not about
  (:func:`~analysis.verdict.verdict.deviant_actions`; every action of a correct session), and it is
  a false alarm when any reason names it; a correct session is a false alarm when it fails;
- the precision of reasons: reasons a deviation explains / all reasons;
- the similarity's histogram over correct and wrong-motion actions, and the actions not scored;
- the range of the actions' duration at the operator's pace (the duration check), correct and
  wrong-motion, and how many fell under the bound;
- every wrong verdict with its reasons.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from analysis.verdict.verdict import OUTPUT, check_against_truth, deviant_actions, read_report
from recorder.errors import AsmcheckError
from recorder.sim.motion import DEVIATIONS
from recorder.sim.truth import truth_deviations, truth_path

BINS = np.linspace(0.0, 1.0, 11)  # similarity histogram edges


def find_suite_sessions(paths: Sequence[Path]) -> list[Path]:
    """Simulated sessions given directly (a folder with ``ground_truth/truth.json``) or as the subfolders of a folder, sorted by name."""
    out: list[Path] = []
    for p in map(Path, paths):
        if truth_path(p).is_file():
            out.append(p)
            continue
        found = sorted(q for q in p.iterdir() if truth_path(q).is_file()) if p.is_dir() else []
        if not found:
            raise AsmcheckError(p, "neither a simulated SESSION (no ground_truth/truth.json) nor a folder of them")
        out += found
    return out


def session_outcome(path: Path, n_actions: int) -> dict:
    """One analysed simulated session: its truth, verdict, reasons and per-action false alarms."""
    deviations = truth_deviations(path)
    if not (path / "analysis" / OUTPUT).is_file():
        raise AsmcheckError(path / "analysis" / OUTPUT, "missing: analyse the sessions first (`asmcheck analyze DIR --jobs N`)")
    report = read_report(path)
    check = check_against_truth(report, deviations)
    deviant = set().union(*(deviant_actions(d, n_actions) for d in deviations)) if deviations else set()
    correct = [a for a in range(1, n_actions + 1) if a not in deviant]
    named = {f.get("action") for f in report["failures"]}
    wrong = {int(d["action"]) for d in deviations if d.get("mode") == "wrong-motion"}
    sims = {"correct": [], "wrong": []}
    durations = {"correct": [], "wrong": []}  # (ratio, passed)
    for a in report.get("actions", []):
        if a["action"] in deviant - wrong:
            continue
        kind = "wrong" if a["action"] in wrong else "correct"
        if a.get("similarity") is not None:
            sims[kind].append(float(a["similarity"]))
        if a.get("duration_ratio") is not None:
            durations[kind].append((float(a["duration_ratio"]), bool(a["duration_passed"])))
    return {
        "session": path.name,
        "path": str(path),
        "mode": deviations[0]["mode"] if deviations else "none",
        "truth": deviations[0]["detail"] if deviations else "a correct assembly",
        "expected": check["expected"],
        "verdict": report["verdict"],
        "matches": check["matches"],
        "explained": check["explained"],
        "unexplained": check["unexplained"],
        "reasons": [{k: f.get(k) for k in ("rank", "category", "time_s", "reason")} for f in report["failures"]],
        "correct_actions": len(correct),
        "false_alarm_actions": sorted(a for a in correct if a in named),
        "not_scored": sorted(a["action"] for a in report.get("actions", []) if not a.get("scored", a.get("similarity") is not None)),
        "similarities": sims,
        "durations": durations,
    }


def _share(k: int, n: int) -> float | None:
    return k / n if n else None


def summarise(outcomes: Sequence[dict]) -> dict:
    """The suite's figures (see the module docstring) from :func:`session_outcome` rows."""
    n = len(outcomes)
    confusion = {
        f"truth {t} / verdict {v}": sum(o["expected"] == t and o["verdict"] == v for o in outcomes) for t in ("pass", "fail") for v in ("pass", "fail")
    }
    modes = {}
    for mode in DEVIATIONS:
        rows = [o for o in outcomes if o["mode"] == mode]
        if rows:
            modes[mode] = {"sessions": len(rows), "detected" if mode != "none" else "passed": _share(sum(o["matches"] for o in rows), len(rows))}
    correct_actions = sum(o["correct_actions"] for o in outcomes)
    false_actions = sum(len(o["false_alarm_actions"]) for o in outcomes)
    correct_sessions = [o for o in outcomes if o["expected"] == "pass"]
    n_reasons = sum(len(o["explained"]) + len(o["unexplained"]) for o in outcomes)
    n_explained = sum(len(o["explained"]) for o in outcomes)
    sims = {k: np.array([s for o in outcomes for s in o["similarities"][k]]) for k in ("correct", "wrong")}
    durations = {k: [d for o in outcomes for d in o.get("durations", {}).get(k, [])] for k in ("correct", "wrong")}
    return {
        "sessions": n,
        "verdict_accuracy": _share(sum(o["matches"] for o in outcomes), n),
        "confusion": confusion,
        "modes": modes,
        "correct_actions": correct_actions,
        "false_alarms_per_correct_action": _share(false_actions, correct_actions),
        "correct_sessions": len(correct_sessions),
        "false_alarms_per_correct_session": _share(sum(o["verdict"] != "pass" for o in correct_sessions), len(correct_sessions)),
        "reasons": n_reasons,
        "reason_precision": _share(n_explained, n_reasons),
        "not_scored_actions": sum(len(o["not_scored"]) for o in outcomes),
        "similarity_histogram": {"edges": BINS.round(2).tolist(), **{k: np.histogram(v, BINS)[0].tolist() for k, v in sims.items()}},
        "duration_ratio": {
            k: {"actions": len(v), "min": min(r for r, _ in v), "max": max(r for r, _ in v), "under_bound": sum(not ok for _, ok in v)} if v else None
            for k, v in durations.items()
        },
        "wrong_verdicts": [o for o in outcomes if not o["matches"]],
    }


def evaluate_suite(paths: Sequence[Path], n_actions: int) -> dict:
    """:func:`summarise` over every simulated session under ``paths``."""
    return summarise([session_outcome(p, n_actions) for p in find_suite_sessions(paths)])


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def _durations(d: dict | None) -> str:
    if d is None:
        return "none measured"
    return f"{d['min']:.3f} to {d['max']:.3f} over {d['actions']}, {d['under_bound']} under the bound"


def summary_lines(s: dict) -> list[str]:
    """The figures as text; the first line is ``verdict accuracy: 0.xxx``."""
    c = s["confusion"]
    lines = [
        f"verdict accuracy: {_fmt(s['verdict_accuracy'])}",
        f"  sessions {s['sessions']}; confusion (rows truth, columns verdict):",
        f"    {'':<12} {'PASS':>6} {'FAIL':>6}",
        f"    {'truth PASS':<12} {c['truth pass / verdict pass']:>6} {c['truth pass / verdict fail']:>6}",
        f"    {'truth FAIL':<12} {c['truth fail / verdict pass']:>6} {c['truth fail / verdict fail']:>6}",
        "  per deviation mode (detected: failed with a reason the truth explains; none: passed):",
    ]
    for mode, m in s["modes"].items():
        key = "passed" if mode == "none" else "detected"
        lines.append(f"    {mode:<14} {m['sessions']:>4} sessions  {key} {_fmt(m[key])}")
    lines += [
        f"  false alarms: {_fmt(s['false_alarms_per_correct_action'])} of {s['correct_actions']} correct actions, "
        f"{_fmt(s['false_alarms_per_correct_session'])} of {s['correct_sessions']} correct sessions",
        f"  reason precision: {_fmt(s['reason_precision'])} of {s['reasons']} reasons explained by the truth",
        f"  actions not scored: {s['not_scored_actions']}",
        "  similarity histogram (bins of 0.1 from 0 to 1):",
        f"    correct actions     {s['similarity_histogram']['correct']}",
        f"    wrong-motion actions {s['similarity_histogram']['wrong']}",
        "  duration at the operator's pace (the duration check):",
        *(f"    {label:<20} {_durations(s['duration_ratio'][k])}" for k, label in (("correct", "correct actions"), ("wrong", "wrong-motion actions"))),
        f"  wrong verdicts: {len(s['wrong_verdicts'])}",
    ]
    for o in s["wrong_verdicts"]:
        lines.append(f"    {o['session']}: truth {o['expected'].upper()} ({o['truth']}), verdict {o['verdict'].upper()}")
        lines += [
            f"      {r['rank']}. [{r['category']}] {r['reason']}" + ("" if r["reason"] in o["explained"] else " (not explained by the truth)")
            for r in o["reasons"]
        ]
    return lines
