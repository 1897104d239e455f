"""Evaluation of stage models on held-out simulated sessions (``asmcheck eval stages``).

Per session: every view's fixture crop at every frame set; the truth is the simulator's stage of
the reference stream's frame. Reported: per-stage precision and recall and the confusion matrix of
per-view predictions (for a group, read for the true stage: by ``settings.stages.fusion``), the accuracy of
each view, the stage timeline accuracy after consensus and the stability filter, and the delay of
each true transition (signed, frame sets from the true change to the transition's dated onset; a
transition farther than ``DETECT_WINDOW`` is no detection, and every transition not matched to a
true change is extra), also listed by transition, so a part that stays hidden shows as one late
transition.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from analysis.stage_models import StageModels
from analysis.stages import infer, prepare_views
from analysis.sync import match_frame_sets
from recorder.config import Procedure, StageSettings
from recorder.session import open_session

DETECT_WINDOW = 15  # a true transition counts as detected by a transition to its stage dated within this many frame sets


@dataclass
class SessionEval:
    """One session's results."""

    truth: np.ndarray  # (T,)
    per_view: np.ma.MaskedArray  # (V, T) prediction read for the true stage (group; single: the model); masked: no image
    active: np.ndarray  # (T,)
    transitions: list[dict]
    true_changes: list[tuple[int, int]]  # (set index, new stage)
    views: list[str]  # the colour streams, in the order of ``per_view``'s rows


def evaluate_session(models: StageModels, session_path: Path, procedure: Procedure, settings: StageSettings) -> SessionEval:
    """One held-out session through the stages step's own inference (:func:`analysis.stages.infer`)."""
    from recorder.sim.station import load_truth

    session = open_session(session_path)
    truth_all = load_truth(session_path)
    views = [n for n, i in session.streams.items() if i.spec.kind == "colour"]
    sets = match_frame_sets({v: session.timestamps(v).host_time_ns for v in views}, {v: session.streams[v].spec.fps for v in views})
    ref = sets.reference
    T = len(sets)
    truth = truth_all["arrays"][ref]["stage"][sets.frame_index[ref].data].astype(np.int64)
    inputs, have, chosen, views = prepare_views(session, procedure, models, sets, settings.every)
    timeline, cells = infer(models, inputs, have, chosen, T, settings)
    per_view = cells.views_over(truth)[0]  # group: read for the true stage
    changes = [(int(t), int(truth[t])) for t in np.flatnonzero(np.diff(truth)) + 1]
    return SessionEval(truth, per_view, timeline.active, timeline.transitions, changes, views)


def summarise(results: list[SessionEval], n_stages: int) -> dict:
    """Precision, recall, confusion, accuracy per view, timeline accuracy, transition delays (all, and
    by transition ``"k->k+1"``) over sessions."""
    truth = np.concatenate([np.repeat(r.truth[None], r.per_view.shape[0], axis=0).ravel() for r in results])
    pred = np.ma.concatenate([np.ma.asarray(r.per_view).ravel() for r in results])
    seen = ~np.ma.getmaskarray(pred)
    conf = np.zeros((n_stages, n_stages), int)
    np.add.at(conf, (truth[seen] - 1, np.ma.getdata(pred)[seen] - 1), 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = np.diag(conf) / conf.sum(axis=1)
        precision = np.diag(conf) / conf.sum(axis=0)
    adjacent = sum(conf[i, j] for i in range(n_stages) for j in range(n_stages) if abs(i - j) == 1) / conf.sum()
    active_ok = np.concatenate([r.active == r.truth for r in results])
    right: dict[str, list[np.ndarray]] = {}
    delays, by_transition, missed, false = [], {}, 0, 0
    for r in results:
        for v, name in enumerate(r.views):
            seen_v = ~np.ma.getmaskarray(np.ma.asarray(r.per_view)[v])
            right.setdefault(name, []).append((np.ma.getdata(r.per_view[v]) == r.truth)[seen_v])
        used = set()
        for t, stage in r.true_changes:
            near = [(abs(tr["set_index"] - t), i) for i, tr in enumerate(r.transitions) if tr["to"] == stage and i not in used]
            near = [x for x in near if x[0] <= DETECT_WINDOW]
            key = f"{int(r.truth[t - 1])}->{stage}"
            if near:
                i = min(near)[1]
                used.add(i)
                delays.append(r.transitions[i]["set_index"] - t)
                by_transition.setdefault(key, []).append(delays[-1])
            else:
                missed += 1
                by_transition.setdefault(key, []).append(None)
        false += len(r.transitions) - len(used)
    return {
        "confusion": conf.tolist(),
        "precision": precision.tolist(),
        "recall": recall.tolist(),
        "macro_precision": float(np.nanmean(precision)),
        "macro_recall": float(np.nanmean(recall)),
        "adjacent_confusion": float(adjacent),
        "view_accuracy": {name: float(np.concatenate(ok).mean()) for name, ok in right.items()},
        "timeline_accuracy": float(active_ok.mean()),
        "transition_delays": delays,
        "delays_by_transition": by_transition,
        "missed_transitions": missed,
        "extra_transitions": false,
    }


def eval_lines(name: str, s: dict) -> list[str]:
    n = len(s["recall"])
    lines = [
        f"{name}: macro precision {s['macro_precision']:.3f}, macro recall {s['macro_recall']:.3f}, adjacent-stage confusion {s['adjacent_confusion']:.3f}"
    ]
    lines.append("  stage      " + "".join(f"{k + 1:>7}" for k in range(n)))
    lines.append("  precision  " + "".join(f"{v:7.3f}" for v in s["precision"]))
    lines.append("  recall     " + "".join(f"{v:7.3f}" for v in s["recall"]))
    lines.append("  confusion (rows: truth, columns: predicted)")
    for k, row in enumerate(s["confusion"]):
        lines.append(f"    {k + 1}  " + "".join(f"{v:7d}" for v in row))
    lines.append("  accuracy per view  " + ", ".join(f"{name} {acc:.3f}" for name, acc in s["view_accuracy"].items()))
    d = s["transition_delays"]
    lines.append(
        f"  transitions: {len(d)} detected, {s['missed_transitions']} missed, {s['extra_transitions']} extra; delay (dated onset - truth) "
        + (f"median {np.median(d):.0f}, from {min(d)} to {max(d)} frame sets" if d else "-")
    )
    by = s["delays_by_transition"]
    if by:
        order = sorted(by, key=lambda key: [int(x) for x in key.split("->")])
        cells = (f"{key}: " + " ".join("-" if x is None else f"{x:+d}" for x in by[key]) for key in order)
        lines.append("  delay by transition (frame sets; '-' missed)  " + "; ".join(cells))
    lines.append(f"timeline accuracy: {s['timeline_accuracy']:.3f}")
    return lines
