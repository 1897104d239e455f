"""Evaluation of stage models on held-out simulated sessions (``asmcheck eval stages``).

Per session: every view's fixture crop at every frame set; the truth is the simulator's stage of
the reference stream's frame. Reported: per-stage precision and recall and the confusion matrix of
per-view predictions (for a group, read for the true stage: by ``settings.stages.combine``), the accuracy of
each view, the stage timeline accuracy after consensus and the stability filter (over every frame
set, and over those whose workpiece shows a stage of the procedure: after a skipped step or one done
out of order it shows none, and a model trained on correct work names the nearest), and the delay of
each true transition (signed, frame sets from the true change to the transition's dated onset; a
transition farther than ``DETECT_WINDOW`` is no detection, and every transition not matched to a
true change is extra), also listed by transition, so a part that stays hidden shows as one late
transition. With several models of each mode, :func:`compare_modes` sets the group against the single
model over the training seeds, with an interval that draws sessions and seeds again.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from analysis.pipeline.sync import match_frame_sets
from analysis.stages.inference import infer, prepare_views
from analysis.stages.models import StageModels
from recorder.arrays import check_shape
from recorder.config import Procedure, StageSettings
from recorder.session import open_session
from recorder.sim.truth import load_truth, shows_a_stage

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
    staged: np.ndarray | None = None  # (T,) bool: the workpiece shows a stage (:func:`recorder.sim.truth.shows_a_stage`); None: every frame set


def evaluate_session(models: StageModels, session_path: Path, procedure: Procedure, settings: StageSettings) -> SessionEval:
    """One held-out session through the stages step's own inference (:func:`analysis.stages.inference.infer`)."""
    session = open_session(session_path)
    truth_all = load_truth(session_path)
    views = [n for n, i in session.streams.items() if i.spec.kind == "colour"]
    sets = match_frame_sets({v: session.timestamps(v).host_time_ns for v in views}, {v: session.streams[v].spec.fps for v in views})
    ref = sets.reference
    T = len(sets)
    truth = truth_all["arrays"][ref]["stage"][sets.frame_index[ref].data].astype(np.int64)
    staged = shows_a_stage(truth_all["arrays"][ref]["parts"][sets.frame_index[ref].data])
    inputs, have, chosen, views = prepare_views(session, procedure, models, sets, settings.every)
    timeline, cells = infer(models, inputs, have, chosen, T, settings)
    per_view = cells.views_over(truth)[0]  # group: read for the true stage
    changes = [(int(t), int(truth[t])) for t in np.flatnonzero(np.diff(truth)) + 1]
    return SessionEval(truth, per_view, timeline.active, timeline.transitions, changes, views, staged)


def view_confusion(result: SessionEval, n_stages: int) -> np.ndarray:
    """``(n_stages, n_stages)`` counts of one session's per-view predictions (rows: truth, columns:
    predicted; stage ``s`` at index ``s - 1``), every view's every frame set with an image."""
    pred = np.ma.asarray(result.per_view)
    truth = np.broadcast_to(result.truth, pred.shape)
    seen = ~np.ma.getmaskarray(pred)
    conf = np.zeros((n_stages, n_stages), np.int64)
    np.add.at(conf, (truth[seen] - 1, np.ma.getdata(pred)[seen] - 1), 1)
    return conf


def view_confusions(results: Sequence[SessionEval], n_stages: int) -> np.ndarray:
    """``(S, n_stages, n_stages)``: :func:`view_confusion` of each of ``S >= 1`` sessions."""
    return np.stack([view_confusion(r, n_stages) for r in results])


def recall_and_adjacent(confusion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Macro recall (the mean over the stages that occur) and adjacent-stage confusion (the share of
    all predictions that name a neighbouring stage of the truth) of ``(..., n, n)`` confusions; each ``(...)``."""
    confusion = np.asarray(confusion)
    check_shape("confusion", confusion, (*[None] * (confusion.ndim - 2), "n", "n"))
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = np.nanmean(np.diagonal(confusion, axis1=-2, axis2=-1) / confusion.sum(axis=-1), axis=-1)
    adjacent = (np.diagonal(confusion, 1, -2, -1).sum(axis=-1) + np.diagonal(confusion, -1, -2, -1).sum(axis=-1)) / confusion.sum(axis=(-2, -1))
    return recall, adjacent


@dataclass(frozen=True)
class ModeComparison:
    """Group models against single models on the same held-out sessions, each model's per-view
    figures pooled over the sessions (:func:`compare_modes`)."""

    group_recall: np.ndarray  # (G,) macro recall of each group model
    single_recall: np.ndarray  # (M,)
    group_adjacent: np.ndarray  # (G,) adjacent-stage confusion
    single_adjacent: np.ndarray  # (M,)
    recall_interval: tuple[float, float]  # 95% interval of the group's mean recall minus the single models'
    adjacent_interval: tuple[float, float]  # the same for adjacent-stage confusion
    sessions: int
    draws: int


def compare_modes(group: Sequence[np.ndarray], single: Sequence[np.ndarray], draws: int = 4000, seed: int = 0) -> ModeComparison:
    """Group against single: each model's figures, and the 95% interval of the difference of the means.

    ``group`` and ``single`` hold one ``(S, n, n)`` array per model (trained with different seeds,
    say): :func:`view_confusions` of the same ``S`` sessions. Each of ``draws`` draws takes
    ``S`` sessions and, for each mode, as many models as it has, all with replacement, and takes the
    difference of the modes' mean figures; the interval is the middle 95% of them. So it shows the
    spread of training seeds as well as of sessions (with one model per mode, only of sessions).
    """
    if not group or not single:
        raise ValueError(f"need at least one model of each mode, got {len(group)} group and {len(single)} single")
    first = check_shape("confusion", np.asarray(group[0]), ("S", "n", "n"))
    S = first.shape[0]
    if S < 1:
        raise ValueError(f"confusion: expected shape (S, n, n) with S >= 1, got {first.shape}")
    arrays = [check_shape("confusion", np.asarray(c), first.shape) for c in (*group, *single)]
    g, m = np.stack(arrays[: len(group)]), np.stack(arrays[len(group) :])  # (G, S, n, n), (M, S, n, n)
    rng = np.random.default_rng(seed)
    counts = np.zeros((draws, S), np.int64)  # how often each draw takes each session
    np.add.at(counts, (np.arange(draws)[:, None], rng.integers(0, S, (draws, S))), 1)
    drawn_g = recall_and_adjacent(np.einsum("ds,gsij->dgij", counts, g))  # each (draws, G)
    drawn_m = recall_and_adjacent(np.einsum("ds,msij->dmij", counts, m))
    pick_g = rng.integers(0, len(group), (draws, len(group)))
    pick_m = rng.integers(0, len(single), (draws, len(single)))
    diff = [np.take_along_axis(a, pick_g, 1).mean(1) - np.take_along_axis(b, pick_m, 1).mean(1) for a, b in zip(drawn_g, drawn_m, strict=True)]
    whole_g, whole_m = recall_and_adjacent(g.sum(axis=1)), recall_and_adjacent(m.sum(axis=1))
    interval = [(float(np.quantile(d, 0.025)), float(np.quantile(d, 0.975))) for d in diff]
    return ModeComparison(whole_g[0], whole_m[0], whole_g[1], whole_m[1], interval[0], interval[1], S, draws)


def comparison_lines(c: ModeComparison) -> list[str]:
    """The lines ``asmcheck eval stages`` prints for :func:`compare_modes`."""
    G, M = len(c.group_recall), len(c.single_recall)
    lines = [f"group against single ({G} group and {M} single models, per view, each pooled over {c.sessions} sessions):"]
    for name, gv, mv, (lo, hi), better in (
        ("macro recall", c.group_recall, c.single_recall, c.recall_interval, np.greater_equal),
        ("adjacent-stage confusion", c.group_adjacent, c.single_adjacent, c.adjacent_interval, np.less_equal),
    ):
        won = int(better(gv[:, None], mv[None, :]).sum())
        lines.append(
            f"  {name}: group mean {gv.mean():.4f} ({gv.min():.4f}-{gv.max():.4f}), single mean {mv.mean():.4f} ({mv.min():.4f}-{mv.max():.4f}); "
            f"group at least as good in {won} of {G * M} pairs; group - single {gv.mean() - mv.mean():+.4f}, "
            f"95% interval {lo:+.4f} to {hi:+.4f} (sessions and models drawn again, {c.draws} draws)"
        )
    return lines


def summarise(results: list[SessionEval], n_stages: int) -> dict:
    """Precision, recall, confusion, accuracy per view, timeline accuracy, transition delays (all, and
    by transition ``"k->k+1"``) over sessions."""
    conf = view_confusions(results, n_stages).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = np.diag(conf) / conf.sum(axis=1)
        precision = np.diag(conf) / conf.sum(axis=0)
    adjacent = recall_and_adjacent(conf)[1]
    active_ok = np.concatenate([r.active == r.truth for r in results])
    staged = np.concatenate([np.ones(len(r.truth), bool) if r.staged is None else r.staged for r in results])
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
        "timeline_accuracy_staged": float(active_ok[staged].mean()) if staged.any() else float("nan"),
        "frame_sets": len(staged),
        "frame_sets_without_stage": int((~staged).sum()),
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
    if s["frame_sets_without_stage"]:
        lines.append(
            f"  timeline accuracy on the {s['frame_sets'] - s['frame_sets_without_stage']} frame sets whose parts in place are a stage of the procedure: "
            f"{s['timeline_accuracy_staged']:.3f}; {s['frame_sets_without_stage']} of {s['frame_sets']} show none (a step skipped or done out of order: "
            "the truth counts the leading parts in place)"
        )
    lines.append(f"timeline accuracy: {s['timeline_accuracy']:.3f}")
    return lines
