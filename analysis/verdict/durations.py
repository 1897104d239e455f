"""Duration check: an action done in much less time than the template's, at the operator's own pace.

A step left out of an action (a screw placed but not driven, a connector pushed but not latched)
can leave a motion that looks like the template's where the hand was seen, and still take less
time. Operators work at different paces, so an action's duration is compared with the template's
(the median over its repetitions) *relative to the session's pace*, the median of that ratio over
the session's actions::

    ratio_a = (d_a / template_a) / median_b(d_b / template_b)

An action fails as done too quickly when ``ratio_a`` is below the bound. The bound comes from the
template's good repetitions the way the similarity's threshold does
(:mod:`analysis.verdict.thresholds`): each repetition's ratios against the other repetitions
(leave-one-out, pooled over the actions) on the log scale give the lower one-sided prediction bound
at ``settings.score.false_alarm_rate``. A few repetitions of one performer vary less than new
operators do, so the bound is never above ``settings.score.duration_bound`` (the cap; 0 turns the
check off). A template of fewer than three repetitions takes the cap. A slow action is not
failed: hesitation and a second look make correct work slower, and an action's cut runs long
where its stage change is read late.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from analysis.verdict.templates import Template
from analysis.verdict.thresholds import lower_prediction_bound


@dataclass(frozen=True)
class DurationBound:
    """The lowest pace-relative duration an action may take, where it came from (``leave-one-out``,
    ``cap`` or ``off``), and the repetitions' leave-one-out ratios."""

    bound: float
    source: str
    loo: tuple[float, ...] = ()


def pace_ratios(durations: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``(..., n)`` action durations and ``(n,)`` template durations, seconds (NaN: the action is missing)
    -> ``(..., n)`` each duration's ratio to the template's, divided by their median over the n actions
    (the pace); NaN stays."""
    r = np.asarray(durations, float) / np.asarray(reference, float)
    return r / np.nanmedian(r, axis=-1, keepdims=True)


def repetition_durations(template: Template) -> tuple[list[int], np.ndarray]:
    """The template's action ids and ``(k, n)`` durations, seconds, of its k repetitions (NaN where a
    repetition lacks an action, or its action has no duration)."""
    ids = sorted({a for r in template.repetitions for a in r.actions})
    D = np.full((len(template.repetitions), len(ids)), np.nan)
    for i, rep in enumerate(template.repetitions):
        for j, a in enumerate(ids):
            act = rep.actions.get(a)
            if act is not None and "start_ns" in act and "end_ns" in act:
                D[i, j] = (act["end_ns"] - act["start_ns"]) / 1e9
    D[D <= 0] = np.nan
    return ids, D


def leave_one_out_ratios(D: np.ndarray) -> np.ndarray:
    """``(k, n)`` repetitions' durations, k >= 3 -> ``(k, n)`` pace ratios of each repetition against the
    median of the others (:func:`pace_ratios`)."""
    D = np.asarray(D, float)
    return np.stack([pace_ratios(D[i], np.nanmedian(np.delete(D, i, axis=0), axis=0)) for i in range(len(D))])


def duration_bound(template: Template, rate: float, cap: float) -> DurationBound:
    """The template's duration bound (see the module docstring); ``cap`` 0 gives a bound of 0 (no check)."""
    return bound_from_durations(repetition_durations(template)[1], rate, cap)


def bound_from_durations(D: np.ndarray, rate: float, cap: float) -> DurationBound:
    """``(k, n)`` seconds of k good repetitions of n actions (NaN: missing) -> the duration bound at the
    false-alarm ``rate``, never above ``cap`` (see the module docstring); ``cap`` 0: a bound of 0 (no check)."""
    if cap <= 0:
        return DurationBound(0.0, "off")
    D = np.asarray(D, float)
    if len(D) < 3:  # with two repetitions each one's reference is the other: the ratios mirror each other
        return DurationBound(cap, "cap")
    loo = leave_one_out_ratios(D)
    x = np.log(loo[np.isfinite(loo)])
    if len(x) < 2:
        return DurationBound(cap, "cap")
    bound = float(np.exp(lower_prediction_bound(x, rate)))
    return DurationBound(min(bound, cap), "leave-one-out" if bound < cap else "cap", tuple(round(float(v), 4) for v in np.exp(x)))


def check_durations(acts: dict, template: Template, bound: DurationBound) -> dict[int, dict]:
    """Each action of ``actions.json`` content against the template's durations.

    Returns action id -> ``{"duration_s", "template_s", "duration_ratio", "duration_bound",
    "duration_passed"}`` for the actions the template has; ``duration_ratio`` is ``None`` where the
    session has fewer than two such actions (no pace to compare with), and the action passes.
    """
    ids, D = repetition_durations(template)
    reference = {a: float(np.median(col[np.isfinite(col)])) for a, col in zip(ids, D.T, strict=True) if np.isfinite(col).any()}
    rows = [a for a in acts.get("actions", []) if int(a["action"]) in reference]
    seconds = np.array([(a["end_ns"] - a["start_ns"]) / 1e9 for a in rows], float)
    ref = np.array([reference[int(a["action"])] for a in rows], float)
    ratios = pace_ratios(seconds, ref) if len(rows) >= 2 else np.full(len(rows), np.nan)
    out = {}
    for a, s, t, q in zip(rows, seconds, ref, ratios, strict=True):
        measured = bool(np.isfinite(q))
        out[int(a["action"])] = {
            "duration_s": round(float(s), 3),
            "template_s": round(float(t), 3),
            "duration_ratio": round(float(q), 4) if measured else None,
            "duration_bound": round(bound.bound, 4),
            "duration_passed": not measured or bool(q >= bound.bound),
        }
    return out


def describe_bound(bound: DurationBound, k: int, rate: float) -> str:
    """One line for ``asmcheck info``."""
    if bound.source == "off":
        return "  duration check: off (settings.score.duration_bound = 0)"
    how = f"from {k} good repetitions at a false-alarm rate of {rate:g}" if bound.source == "leave-one-out" else "the cap, settings.score.duration_bound"
    if bound.loo:
        how += f"; their leave-one-out ratios {min(bound.loo):.2f}-{max(bound.loo):.2f}"
    return f"  duration check: an action fails below {bound.bound:.3g} of the template's time at the operator's pace ({how})"
