"""Actions step: cut the session into the actions between stages (thesis 5.3).

Action k (taking the workpiece from stage k to k + 1) ends at the confirmed transition to stage
k + 1 and starts when the hand enters work area k (the right hand's palm centre inside the area's
box, grown by a margin and extended upwards), searched after the previous action's end; if the
hand is never seen there, it starts at the previous action's end. Flags (each with its evidence in
``evidence``, same order: the areas and frame sets of a visit, the earlier completion of a
repeated action, the later actions completed before an out-of-order one): ``repeated``
(an action completed again after a backward transition, i.e. rework), ``missing`` (never
completed), ``out of order`` (completed before the action before it), and ``hand went to area b
before area a``: during the action the hand dwelt (``VISIT_DWELL_S``) in another action's work
area (:func:`area_sequence`) before its own, the trace of a part taken in the wrong order or of a
skipped action. A dwell in the area of an earlier action that the stage went past without completing
(a jump over its stage) is that action's own trace, done late (a swap) or passed by: it is listed with
the missing action (``late``: the action, its area, the action during which, the frame set), not as a
flag of the action during which it happened. Output ``analysis/actions.json``.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from analysis.hands.keypoints3d import OUTPUT as KEYPOINTS
from analysis.hands.keypoints3d import read_keypoints3d
from analysis.pipeline.context import StepContext, read_output_json
from analysis.stages.step import OUTPUT as STAGES
from analysis.stages.step import read_stages, read_transitions
from recorder.config import Procedure, WorkArea

OUTPUT = "actions.json"
PALM = [0, 5, 9, 13, 17]
VISIT_DWELL_S = 0.5  # a visit to a work area: the palm in its box for at least this long (docs/experiments.md)


def area_sequence(procedure: Procedure, palm: np.ndarray) -> np.ndarray:
    """``(T, 3)`` palm centres -> ``(T,)`` int: the work area the palm is in (0: none). Where the grown
    boxes of neighbouring areas overlap, the area whose centre is nearest (in the table plane) wins."""
    out = np.zeros(len(palm), np.int64)
    best = np.full(len(palm), np.inf)
    for area in procedure.areas:
        inside = in_area(palm, area)
        with np.errstate(invalid="ignore"):
            d = np.linalg.norm(palm[:, :2] - np.asarray(area.center_m[:2]), axis=1)
        take = inside & (d < best)
        out[take] = area.id
        best[take] = d[take]
    return out


def first_visit(inside: np.ndarray, dwell: int) -> int | None:
    """Index of the first run of at least ``dwell`` consecutive True values in ``(T,)`` bool, or ``None``."""
    if dwell <= 1:
        hits = np.flatnonzero(inside)
        return int(hits[0]) if hits.size else None
    if inside.size < dwell:  # also an empty window (a transition dated at the previous one's frame set)
        return None
    run = np.convolve(inside.astype(int), np.ones(dwell, int), mode="valid")
    hits = np.flatnonzero(run == dwell)
    return int(hits[0]) if hits.size else None


def in_area(points: np.ndarray, area: WorkArea, margin_m: float = 0.05, above_m: float = 0.25) -> np.ndarray:
    """``(T, 3)`` world points (NaN allowed) -> ``(T,)`` bool: inside the area's box grown by
    ``margin_m`` sideways and extended ``above_m`` upwards (world -z)."""
    c = np.asarray(area.center_m)
    h = np.asarray(area.size_m) / 2
    lo = c - h - [margin_m, margin_m, above_m]
    hi = c + h + [margin_m, margin_m, margin_m]
    with np.errstate(invalid="ignore"):
        return np.all((points >= lo) & (points <= hi), axis=1)


def segment_actions(procedure: Procedure, transitions: list[dict], palm: np.ndarray | None, time_ns: np.ndarray) -> dict:
    """Actions from stage transitions and the hand's path.

    Parameters
    ----------
    procedure
        Actions and areas.
    transitions
        ``{"set_index", "from", "to"}`` in time order.
    palm
        ``(T, 3)`` palm centre in the world frame (NaN where unknown), or None.
    time_ns
        ``(T,)`` frame set times.
    """
    actions = []
    completed: dict[int, int] = {}
    prev_end = 0
    flags = []
    period_s = float(np.median(np.diff(time_ns))) / 1e9 if len(time_ns) > 1 else 1.0
    dwell = max(2, round(VISIT_DWELL_S / period_s)) if period_s > 0 else 2
    visits = None if palm is None else area_sequence(procedure, palm)
    late: dict[int, dict] = {}  # passed-over action -> the first visit to its area during a later action
    for tr in transitions:
        if tr["to"] != tr["from"] + 1:
            if tr["to"] < tr["from"]:
                flags.append(f"stage went back {tr['from']} -> {tr['to']} at frame set {tr['set_index']} (rework)")
            else:
                flags.append(f"stage jumped {tr['from']} -> {tr['to']} at frame set {tr['set_index']}")
            prev_end = tr["set_index"]  # the next action starts after the part came out again, or after the jump
            continue
        k = tr["from"]  # action k takes stage k to k + 1
        action = next((a for a in procedure.actions if a.from_stage == k), None)
        if action is None:
            continue
        end = tr["set_index"]
        start, how = prev_end, "end of previous action"
        if palm is not None:
            inside = in_area(palm[prev_end:end], procedure.area(action.area))
            hits = np.flatnonzero(inside)
            if hits.size:
                start, how = prev_end + int(hits[0]), f"hand entered area {action.area}"
        item_flags, evidence = [], []
        if visits is not None:
            window = visits[prev_end:end]
            own = first_visit(window == action.area, dwell)
            for other in procedure.actions:
                if other.area == action.area:
                    continue
                seen = first_visit(window == other.area, dwell)
                if seen is not None and other.id < action.id and other.id not in completed:
                    # the stage went past `other` without completing it: this visit is its late execution (a swap) or a pass-by
                    late.setdefault(other.id, {"action": other.id, "name": other.name, "area": other.area, "during": action.id, "visited_set": prev_end + seen})
                elif seen is not None and (own is None or seen < own):
                    item_flags.append(f"hand went to area {other.area} (action {other.id}'s part) before area {action.area}")
                    own_at = None if own is None else prev_end + own
                    evidence.append(
                        {
                            "check": "area",
                            "visited_area": other.area,
                            "part_of": other.id,
                            "own_area": action.area,
                            "visited_set": prev_end + seen,
                            "own_set": own_at,
                        }
                    )
        if action.id in completed:
            item_flags.append("repeated")
            evidence.append({"check": "repeated", "first_end_set": completed[action.id]})
        if any(a > action.id for a in completed):
            item_flags.append("out of order")
            evidence.append({"check": "order", "completed_before": sorted(a for a in completed if a > action.id)})
        completed[action.id] = end
        actions.append(
            {
                "action": action.id,
                "name": action.name,
                "start_set": int(start),
                "end_set": int(end),
                "start_ns": int(time_ns[start]),
                "end_ns": int(time_ns[end]),
                "start_from": how,
                "flags": item_flags,
                "evidence": evidence,
            }
        )
        prev_end = end
    missing = [a.id for a in procedure.actions if a.id not in completed]
    late_visits = [late[m] for m in missing if m in late]
    flags += [f"action {m} never completed" + (f" (the hand went to its area during action {late[m]['during']})" if m in late else "") for m in missing]
    flags += [f"action {a['action']} {f}" for a in actions for f in a["flags"]]
    return {"actions": actions, "missing": missing, "late": late_visits, "flags": flags}


def run(ctx: StepContext) -> list[str]:
    """The pipeline step (see the module docstring)."""
    stages = read_stages(ctx.analysis_dir / STAGES)
    transitions = read_transitions(ctx.session.path)
    palm = None
    kp_path = ctx.analysis_dir / KEYPOINTS
    if kp_path.exists():
        X = read_keypoints3d(kp_path)["X"]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # frame sets without a hand
            palm = np.nanmean(X[:, PALM], axis=1)
    result = segment_actions(ctx.procedure, transitions, palm, stages["time_ns"])
    ctx.output(OUTPUT).write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    ctx.progress(1, 1)
    lines = [f"{len(result['actions'])} actions: " + ", ".join(f"{a['action']} [{a['start_set']}, {a['end_set']}]" for a in result["actions"])]
    lines += [f"  FLAG {f}" for f in result["flags"]]
    return lines


def read_actions(session_path: Path) -> dict:
    """``SESSION/analysis/actions.json`` (``actions``, ``missing``, ``flags``)."""
    return read_output_json(session_path, OUTPUT, "analyse the session with stage models first (`asmcheck analyze`)")
