"""Score step: each action's similarity to the standard template (thesis 3.3), against its threshold.

For every action of ``analysis/actions.json`` the right hand's 3D keypoints over the action's frame
sets are compared by the Siamese model (``settings.score.model``) with every repetition of the
template's action, each pair over the share of the action's time where both have a fused hand
(:func:`~analysis.similarity.motion_data.common_spans`: a hand first seen halfway through its
action is compared with the second half of each repetition, not with the whole; frame sets between
without one are interpolated by the model's normalisation, which resamples the motion to a fixed
length). A repetition that shares less than ``settings.score.min_hand_share`` of the action's time
with the action is left out. The action's similarity is the median or best over the repetitions
(``settings.score.combine``). It passes
when it reaches the action's threshold: ``settings.score.threshold`` where set (one threshold for
every action, e.g. from labelled sessions), else the action's threshold from the template's good
repetitions (:mod:`analysis.verdict.thresholds`), stored with the template and recomputed here
when the model or a setting changed since. An action whose hand was fused in fewer than
``settings.score.min_hand_share`` of its frame sets (a frame set has the hand when most of its joints
are fused: :func:`~analysis.similarity.motion_data.hand_frames`), or with a joint fused in none of them,
is *not scored*: it cannot pass, and the report says why. Each action's duration is also checked
against the template's at the operator's pace (:mod:`analysis.verdict.durations`): ``duration_passed``
is false for an action done in much less time. Output ``analysis/scores.json``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from analysis.hands.keypoints3d import OUTPUT as KEYPOINTS
from analysis.hands.keypoints3d import read_keypoints3d
from analysis.pipeline.context import StepContext, read_output_json
from analysis.similarity.motion_data import Motion, comparable_cuts, fused_count, unfused_joints
from analysis.verdict import actions as actions_step
from analysis.verdict.durations import check_durations, duration_bound
from analysis.verdict.templates import Template, load_template, store_thresholds
from analysis.verdict.thresholds import ActionThreshold, combine, from_record, matches, template_thresholds
from recorder.config import Procedure
from recorder.errors import AsmcheckError
from recorder.sim.truth import wrong_motion_actions

logger = logging.getLogger(__name__)

OUTPUT = "scores.json"


def action_motion(X: np.ndarray, start: int, end: int) -> tuple[np.ndarray, float]:
    """One action's hand: ``(F, 21, 3)`` metres over its frame sets (NaN where not fused), and the
    share of them with a fused hand (:func:`~analysis.similarity.motion_data.hand_frames`: most of
    its joints fused)."""
    seg = X[start : end + 1]
    return seg, fused_count(seg) / len(seg) if len(seg) else 0.0


def score_actions(procedure: Procedure, acts: dict, X: np.ndarray, template: Template, model: Any, thresholds: Mapping[int, ActionThreshold]) -> list[dict]:
    """Similarity of each action to its template action's repetitions, and whether it passes its threshold.

    Parameters
    ----------
    acts
        ``actions.json`` content.
    X
        ``(T, 21, 3)`` smoothed 3D keypoints, metres, world frame (NaN where not fused).
    template
        The procedure's registered template.
    model
        A loaded :class:`~analysis.similarity.model.SimilarityModel` (``.score(motions, pairs)``).
    thresholds
        Action id -> its threshold (:func:`thresholds_for`).
    """
    settings = procedure.settings.score
    rows: list[dict] = []
    motions: list[Motion] = []
    jobs = []  # (row index, indices of the pairs of its repetitions)
    pairs: list[tuple[int, int]] = []
    for act in acts.get("actions", []):
        aid = int(act["action"])
        th = thresholds.get(aid)
        row = {
            "action": aid,
            "name": act["name"],
            "start_set": act["start_set"],
            "end_set": act["end_set"],
            "threshold": None if th is None else th.threshold,
            "threshold_source": None if th is None else th.source,
        }
        joints, share = action_motion(X, act["start_set"], act["end_set"])
        row["hand_share"] = round(share, 3)
        never = unfused_joints(joints)
        refs = template.scorable_joints(aid)
        compared = [c for c in (comparable_cuts(joints, r, settings.min_hand_share) for r in refs) if c is not None]
        if not refs or th is None:
            row.update(
                scored=False, similarity=None, per_repetition=[], passed=False, reason=f"not scored: the template has no usable hand data for action {aid}"
            )
        elif share < settings.min_hand_share or fused_count(joints) < 2:
            row.update(
                scored=False, similarity=None, per_repetition=[], passed=False,
                reason=f"not scored: the hand was fused in {share:.0%} of the action's frame sets (needs {settings.min_hand_share:.0%})",
            )  # fmt: skip
        elif len(never):
            row.update(
                scored=False, similarity=None, per_repetition=[], passed=False,
                reason=f"not scored: joint {', '.join(map(str, never))} of the hand was fused in none of the action's frame sets",
            )  # fmt: skip
        elif not compared:
            row.update(
                scored=False, similarity=None, per_repetition=[], passed=False,
                reason=f"not scored: the hand was fused at no time that a template repetition shares for {settings.min_hand_share:.0%} of the action",
            )  # fmt: skip
        else:
            jobs.append((len(rows), list(range(len(pairs), len(pairs) + len(compared)))))
            for a, b in compared:
                pairs.append((len(motions), len(motions) + 1))
                motions += [Motion(a, str(aid), "session", "session"), Motion(b, str(aid), "template", str(template.folder))]
        rows.append(row)
    if jobs:
        sims = np.asarray(model.score(motions, np.array(pairs)), float)
        for r, idx in jobs:
            per = sims[idx]
            s = float(combine(per, settings.combine))
            th = rows[r]["threshold"]
            passed = s >= th
            rows[r].update(
                scored=True,
                similarity=round(s, 4),
                per_repetition=[round(float(v), 4) for v in per],
                passed=passed,
                reason="" if passed else f"similarity {s:.3g} to the template is below the threshold {th:.3g} ({rows[r]['threshold_source']})",
            )
    durations = check_durations(acts, template, duration_bound(template, settings.false_alarm_rate, settings.duration_bound))
    for row in rows:
        row.update(durations.get(row["action"], {"duration_ratio": None, "duration_passed": True}))
    return rows


def model_identity(folder: Path) -> dict:
    """What stored thresholds are checked against: the model folder, its weights' fingerprint and its calibrated threshold (the floor)."""
    from analysis.similarity.model import calibrated_threshold, model_fingerprint

    floor, source = calibrated_threshold(folder)
    return {"folder": str(folder), "fingerprint": model_fingerprint(folder), "floor": floor, "floor_from": source.name}


def thresholds_for(
    procedure: Procedure, template: Template, model: Any, model_folder: Path, use_setting: bool = True
) -> tuple[dict[int, ActionThreshold], dict]:
    """Each action's threshold and a description of where they came from.

    ``settings.score.threshold`` where set (and ``use_setting``); else the template's stored
    thresholds when they were computed with this model and these settings, else computed now from
    its repetitions (not stored: analyses run in parallel)."""
    settings = procedure.settings.score
    if use_setting and settings.threshold is not None:
        th = ActionThreshold(settings.threshold, "setting")
        return {a.id: th for a in procedure.actions}, {"source": "settings.score.threshold", "threshold": settings.threshold}
    model_id = model_identity(model_folder)
    if matches(template.thresholds, settings, model_id):
        record, how = template.thresholds, "the template's stored thresholds"
    else:
        record, how = template_thresholds(template, model, settings, model_id), "from the template's repetitions (none stored for this model and settings)"
        logger.info("%s: thresholds computed %s", template.folder, how)
    return from_record(record), {"source": how, **{k: v for k, v in record.items() if k != "actions"}}


def store_template_thresholds(template: Template, procedure: Procedure) -> Template:
    """Compute the template's thresholds from its repetitions with ``settings.score.model`` and store them
    with it (:func:`~analysis.verdict.templates.store_thresholds`); without a model, the template unchanged."""
    if not procedure.settings.score.model:
        return template
    folder = Path(procedure.settings.score.model)
    record = template_thresholds(template, load_score_model(procedure), procedure.settings.score, model_identity(folder))
    return store_thresholds(template, record)


def load_score_model(procedure: Procedure) -> Any:
    """The similarity model named by ``settings.score.model``, on ``settings.compute.device``."""
    from analysis.device import resolve_device
    from analysis.similarity.model import load_model

    return load_model(Path(procedure.settings.score.model), resolve_device(procedure.settings.compute.device))


def missing(procedure: Procedure) -> str | None:
    """Why the score step cannot run, or ``None``."""
    if not procedure.settings.stages.models:
        return "needs the stages step"
    if not procedure.settings.score.model:
        return "no similarity model (settings.score.model; train one with `asmcheck train similarity`)"
    try:
        if load_template(procedure) is None:
            return f"no template registered for {procedure.name!r} (asmcheck template add S1 S2 S3)"
    except AsmcheckError as exc:
        return exc.message
    return None


def run(ctx: StepContext) -> list[str]:
    """The pipeline step (see the module docstring)."""
    template = load_template(ctx.procedure)
    if template is None:
        raise AsmcheckError(None, f"no template registered for {ctx.procedure.name!r}")
    if Path(template.session).resolve() == ctx.session.path.resolve():
        logger.info("%s is the template's own session", ctx.session.path)
    acts = actions_step.read_actions(ctx.session.path)
    X = read_keypoints3d(ctx.analysis_dir / KEYPOINTS)["X"]
    model = load_score_model(ctx.procedure)
    thresholds, how = thresholds_for(ctx.procedure, template, model, Path(ctx.procedure.settings.score.model))
    rows = score_actions(ctx.procedure, acts, X, template, model, thresholds)
    result = {
        "template": str(template.folder),
        "repetitions": len(template.repetitions),
        "model": ctx.procedure.settings.score.model,
        "thresholds": how,
        "actions": rows,
    }
    ctx.output(OUTPUT).write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    ctx.progress(1, 1)
    lines = []
    for r in rows:
        sim = "-" if r["similarity"] is None else f"{r['similarity']:.2f}"
        verdict = "pass" if r["passed"] else ("NOT SCORED " if not r["scored"] else "FAIL ") + r["reason"]
        if not r["duration_passed"]:
            verdict += "; FAIL " + duration_reason(r)
        lines.append(f"action {r['action']} ({r['name']}): similarity {sim}  {verdict}")
    return lines


def duration_reason(row: dict) -> str:
    """Why a score row failed the duration check, for the terminal and the report."""
    return (
        f"took {row['duration_s']:.1f} s, {row['duration_ratio']:.2f} of the template's {row['template_s']:.1f} s at the operator's pace "
        f"(bound {row['duration_bound']:.2f}): part of the action may have been left out"
    )


def read_scores(session_path: Path) -> dict:
    """``analysis/scores.json`` of a session."""
    return read_output_json(session_path, OUTPUT, "run `asmcheck analyze` with a similarity model and a template")


def calibrate_threshold(session_paths: list[Path], procedure: Procedure, template: Template, model: Any, model_folder: Path) -> dict[str, Any]:
    """The labelled threshold (one for every action) chosen on labelled analysed sessions, beside the
    template's thresholds from good repetitions only.

    Every action of every session is scored against the template; an action is *correct* unless
    the session's simulator truth (``ground_truth/truth.json``) marks it as done with the wrong
    motion. The labelled threshold is the one that best separates the two (accuracy over actions).
    Returns both thresholds' accuracy, false-alarm rate (correct actions failed) and detection rate
    (wrong-motion actions failed) on these actions, and the per-action rows (``passed``: at the
    template's thresholds). Actions with too little hand data are listed and left out.
    """
    from analysis.similarity.features import best_threshold, pair_metrics

    thresholds, how = thresholds_for(procedure, template, model, model_folder, use_setting=False)
    rows = []
    for path in session_paths:
        path = Path(path)
        wrong = wrong_motion_actions(path)
        acts = actions_step.read_actions(path)
        X = read_keypoints3d(path / "analysis" / KEYPOINTS)["X"]
        for r in score_actions(procedure, acts, X, template, model, thresholds):
            rows.append({"session": path.name, **r, "correct": r["action"] not in wrong})
    scored = [r for r in rows if r["scored"]]
    if not scored or len({r["correct"] for r in scored}) < 2:
        raise AsmcheckError(None, "need scored actions of both kinds (correct, and wrong-motion from the simulator's truth) to calibrate")
    s = np.array([r["similarity"] for r in scored])
    y = np.array([r["correct"] for r in scored])
    th = best_threshold(s, y)
    labelled = s >= th
    own = np.array([r["passed"] for r in scored])
    return {
        "threshold": float(th),
        "metrics": pair_metrics(s, y, th),
        "labelled": rates(labelled, y),
        "template": rates(own, y),
        "template_thresholds": {a: t.threshold for a, t in sorted(thresholds.items())},
        "template_source": how,
        "rows": rows,
    }


def rates(passed: np.ndarray, correct: np.ndarray) -> dict[str, float]:
    """Accuracy, false-alarm rate (correct failed / correct) and detection rate (wrong failed / wrong) of pass decisions."""
    passed, correct = np.asarray(passed, bool), np.asarray(correct, bool)
    return {
        "accuracy": float((passed == correct).mean()),
        "false_alarm_rate": float((~passed & correct).sum() / max(1, correct.sum())),
        "detection_rate": float((~passed & ~correct).sum() / max(1, (~correct).sum())),
    }
