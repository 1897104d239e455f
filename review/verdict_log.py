"""The verdict in the review recording: a document, every reason at its own time, the similarity per action as bars.

``verdict`` is one markdown document (static: it reads the same at any time): the verdict, its
reasons with their times, structural ones (stage order, actions) first, and a table of the actions
with their similarity and threshold. ``reasons`` holds each reason as a text log entry at its own
frame set, so the reasons view lists them with their times and a click on one's time moves the time
cursor there; ``stages/failures`` marks them on the stage plot. Rerun's markdown links
(``recording://``) select entities and cannot move the time cursor, hence the log.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import rerun as rr

from review import layout
from review.log import time_columns

KIND_ORDER = {"stage": 0, "action": 1, "similarity": 2, "duration": 3, "not scored": 4}  # structural reasons first, for reports without ranks
PASSED_COLOUR, FAILED_COLOUR, THRESHOLD_COLOUR = (60, 190, 90), (230, 60, 60), (160, 160, 160, 110)


def reasons_in_order(report: dict, last_set: int) -> list[dict]:
    """The report's failures in the verdict's ``rank`` (structural first, then the motion, then what was not
    scored; a report without ranks: stages, then actions, then similarity, stable within a kind), each with
    ``set_index`` clipped to ``0 .. last_set`` (a report written before reasons had frame sets: the last one)."""
    failures = report.get("failures", [])
    if all("rank" in f for f in failures):
        rows = sorted(failures, key=lambda f: f["rank"])
    else:
        rows = sorted(failures, key=lambda f: KIND_ORDER.get(f.get("kind"), len(KIND_ORDER)))
    return [{**f, "set_index": min(int(f.get("set_index", last_set)), last_set)} for f in rows]


def verdict_markdown(report: dict, reasons: Sequence[dict], time_s: np.ndarray, scores: dict | None) -> str:
    """The verdict document: the verdict, the reasons with their times, the actions' similarity.

    ``time_s`` is the ``(T,)`` time of every frame set, seconds from the first.
    """
    verdict = report["verdict"].upper()
    lines = [f"# Verdict: {verdict}", ""]
    if reasons:
        lines += [
            f"**{len(reasons)} reason{'s' if len(reasons) != 1 else ''}**, structural first; "
            "a click on a time in the *reasons* view below moves the timeline there.",
            "",
            "| time | frame set | kind | reason |",
            "|---:|---:|---|---|",
        ]
        lines += [f"| {time_s[r['set_index']]:.1f} s | {r['set_index']} | {r.get('kind', '')} | {r['reason']} |" for r in reasons]
    else:
        lines.append("Every check passed: the stages went in order, every action was found once and matched the template.")
    rows = (scores or {}).get("actions", [])
    if rows:
        lines += ["", "## Actions", "", "| action | time | similarity | threshold | duration at the pace | |", "|---|---:|---:|---:|---:|---|"]
        for r in rows:
            sim = "–" if r["similarity"] is None else f"{r['similarity']:.3f}"
            marks = [] if r["passed"] else [r["reason"]]
            if not r.get("duration_passed", True):
                marks.append(f"too quick: under the bound {r['duration_bound']:.2f}")
            mark = "**FAIL** " + "; ".join(marks) if marks else "pass"
            span = f"{time_s[r['start_set']]:.1f}–{time_s[min(r['end_set'], len(time_s) - 1)]:.1f} s"
            threshold = "–" if r.get("threshold") is None else f"{r['threshold']:.3g}"
            pace = "–" if r.get("duration_ratio") is None else f"{r['duration_ratio']:.2f}"
            lines.append(f"| {r['action']} {r['name']} | {span} | {sim} | {threshold} | {pace} | {mark} |")
    damaged = report.get("damaged", [])
    if damaged:
        lines += ["", f"Given without the frames of {len(damaged)} damaged segment{'s' if len(damaged) != 1 else ''}: " + ", ".join(d["file"] for d in damaged)]
    return "\n".join(lines)


def log_verdict(rec: rr.RecordingStream, report: dict, scores: dict | None, frame_time_ns: np.ndarray, active_stage: np.ndarray | None) -> None:
    """The verdict document, the reasons at their times, and a marker at each reason on the stage plot.

    ``frame_time_ns``: ``(T,)`` time of every frame set since the first; ``active_stage``: ``(T,)`` the
    active stage per frame set (NaN where none) or ``None`` (no stages: no markers).
    """
    last = len(frame_time_ns) - 1
    reasons = reasons_in_order(report, last)
    text = verdict_markdown(report, reasons, frame_time_ns / 1e9, scores)
    rec.log(layout.VERDICT, rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
    if not reasons:
        return
    frame = np.array([r["set_index"] for r in reasons], np.int64)
    order = np.argsort(frame, kind="stable")
    texts = [f"{reasons[i].get('kind', '')}: {reasons[i]['reason']}" for i in order]
    rec.send_columns(
        layout.REASONS, indexes=time_columns(frame[order], frame_time_ns[frame[order]]), columns=rr.TextLog.columns(text=texts, level=["ERROR"] * len(texts))
    )
    if active_stage is None:
        return
    y = np.asarray(active_stage, float)[frame[order]]
    keep = np.isfinite(y)
    if keep.any():
        rec.log(layout.FAILURES, rr.SeriesPoints(names="a reason of the verdict", colors=FAILED_COLOUR, markers="cross", marker_sizes=8.0), static=True)
        rec.send_columns(
            layout.FAILURES, indexes=time_columns(frame[order][keep], frame_time_ns[frame[order][keep]]), columns=rr.Scalars.columns(scalars=y[keep])
        )


def log_similarity(rec: rr.RecordingStream, scores: dict) -> None:
    """Each scored action's similarity as a bar at its action id (green: passed, red: failed), over a
    grey bar at its threshold (static)."""
    rows = [r for r in scores.get("actions", []) if r["similarity"] is not None]
    if not rows:
        return
    ids = np.array([r["action"] for r in rows], float)
    sims = np.array([r["similarity"] for r in rows], float)
    passed = np.array([r["passed"] for r in rows], bool)
    rec.log(
        layout.similarity("threshold"),
        rr.BarChart(np.array([r["threshold"] for r in rows], float), abscissa=ids, widths=np.full(len(ids), 0.9), color=THRESHOLD_COLOUR),
        static=True,
    )
    for kind, pick, colour in (("passed", passed, PASSED_COLOUR), ("failed", ~passed, FAILED_COLOUR)):
        if pick.any():
            rec.log(layout.similarity(kind), rr.BarChart(sims[pick], abscissa=ids[pick], widths=np.full(int(pick.sum()), 0.5), color=colour), static=True)
