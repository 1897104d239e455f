"""Score thresholds from good repetitions only: the actions' threshold from the leave-one-out
similarities of the template's repetitions, at a false-alarm rate the user sets.

With k correct repetitions of an action, repetition i scored against the other k - 1 (combined by
their median or best, as a new action is against all k) gives k similarities of a *correct*
action; nothing labelled wrong is needed. The similarities live on the model's logit scale
(``log(s / (1 - s))``, where a sigmoid output near 0 or 1 is spread out again). A few repetitions of
one performer set say little about how a new operator's action scores against them: the
repetitions of one action can agree closely (0.99) where some new operators' correct actions score
0.16-0.69 against them (docs/experiments.md). So the bound is pooled over the actions: with the mean ``m`` and
standard deviation ``sd`` of all ``n`` leave-one-out similarities of the actions with at least two,
every such action's threshold is the lower one-sided prediction bound::

    logit(threshold) = m - t(1 - rate; n - 1) * sd * sqrt(1 + 1 / n)

which a fresh correct action falls below with probability ``rate`` where the logits are normal. It
never drops below the model's calibrated threshold (the floor). An action with fewer than two
leave-one-out similarities (a template of one session, or repetitions too little seen to pair) takes
the floor.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from analysis.similarity.motion_data import Motion, comparable_cuts
from analysis.verdict.templates import Template
from recorder.config import ScoreSettings

#: how the stored leave-one-out similarities paired the repetitions: thresholds stored otherwise (by
#: earlier versions, over each repetition's whole fused span) are computed again
PAIRING = "common time with the hand"
#: how the bound was drawn from them (thresholds stored otherwise, one bound per action, are computed again)
BOUND = "pooled over the actions"
EPS = 1e-6  # similarities are clipped to [EPS, 1 - EPS] before the logit (a float32 sigmoid saturates)


@dataclass(frozen=True)
class ActionThreshold:
    """One action's threshold and where it came from (``leave-one-out``, ``floor`` or ``setting``)."""

    threshold: float
    source: str
    loo: tuple[float, ...] = ()  # the repetitions' leave-one-out similarities

    def to_json(self) -> dict:
        return {"threshold": self.threshold, "source": self.source, "loo": list(self.loo)}


def logit(s: np.ndarray) -> np.ndarray:
    """Similarities in [0, 1] -> the logit scale, clipped at :data:`EPS`."""
    s = np.clip(np.asarray(s, float), EPS, 1 - EPS)
    return np.log(s / (1 - s))


def combine(similarities: np.ndarray, how: str, axis: int = -1) -> np.ndarray:
    """One action's similarity to several repetitions: their ``median`` or ``max`` along ``axis``."""
    if how == "median":
        return np.median(similarities, axis=axis)
    if how == "max":
        return np.max(similarities, axis=axis)
    raise ValueError(f"combine must be 'median' or 'max', got {how!r}")


def leave_one_out(matrix: np.ndarray, how: str) -> np.ndarray:
    """``(k, k)`` similarities of k repetitions to each other (row i: repetition i against each column;
    the diagonal is not read; NaN: a pair not compared) -> ``(k',)``: each repetition against the
    others it was compared with, combined by ``how``; a repetition compared with none is left out."""
    k = len(matrix)
    rows = np.asarray(matrix, float)[~np.eye(k, dtype=bool)].reshape(k, k - 1)
    return np.array([float(combine(r[np.isfinite(r)], how)) for r in rows if np.isfinite(r).any()])


def lower_prediction_bound(x: np.ndarray, rate: float) -> float:
    """``(n,)`` values, n >= 2 -> the lower one-sided prediction bound that a fresh draw of their (normal)
    distribution falls below with probability ``rate``: ``mean - t(1 - rate; n - 1) * sd * sqrt(1 + 1 / n)``."""
    from scipy.stats import t as student_t

    x = np.asarray(x, float)
    n = len(x)
    return float(x.mean() - student_t.ppf(1 - rate, n - 1) * x.std(ddof=1) * np.sqrt(1 + 1 / n))


def loo_thresholds(loo: Mapping[int, np.ndarray], rate: float, floor: float) -> dict[int, ActionThreshold]:
    """Per action, the threshold from the repetitions' leave-one-out similarities (see the module docstring).

    Parameters
    ----------
    loo
        Action id -> ``(k_a,)`` leave-one-out similarities in [0, 1] (``k_a`` < 2: the action takes the floor).
    rate
        The false-alarm rate, in (0, 0.5].
    floor
        The lowest threshold, the model's calibrated one.
    """
    out = {a: ActionThreshold(floor, "floor", tuple(float(x) for x in v)) for a, v in loo.items()}
    usable = [a for a, v in loo.items() if len(v) >= 2]
    if not usable:
        return out
    x = logit(np.concatenate([np.asarray(loo[a], float) for a in usable]))
    bound = lower_prediction_bound(x, rate)
    th = float(1 / (1 + np.exp(-bound)))
    source = "leave-one-out" if th > floor else "floor"
    for a in usable:
        out[a] = ActionThreshold(max(th, floor), source, tuple(float(v) for v in loo[a]))
    return out


def repetition_matrices(template: Template, model: Any, min_share: float) -> dict[int, np.ndarray]:
    """Per action, the ``(k, k)`` similarities of the template's repetitions to each other (diagonal NaN),
    by ``model`` (``.score(motions, pairs)``); each pair over the share of the action's time where both
    have the hand (:func:`~analysis.similarity.motion_data.common_spans`), as a new action is scored;
    a pair sharing less than ``min_share`` of it stays NaN."""
    out = {}
    for action in sorted({a for r in template.repetitions for a in r.joints}):
        reps = template.scorable_joints(action)
        k = len(reps)
        m = np.full((k, k), np.nan)
        motions, idx = [], []
        for i in range(k):
            for j in range(k):
                cut = comparable_cuts(reps[i], reps[j], min_share) if i != j else None
                if cut is not None:
                    idx.append((i, j, len(motions)))
                    motions += [Motion(x, str(action), "template", str(template.folder)) for x in cut]
        if idx:
            at = np.array(idx)
            m[at[:, 0], at[:, 1]] = model.score(motions, np.stack([at[:, 2], at[:, 2] + 1], axis=1))
        out[action] = m
    return out


def template_thresholds(template: Template, model: Any, settings: ScoreSettings, model_id: dict) -> dict:
    """The template's per-action thresholds from its repetitions (``template.json``'s ``thresholds``).

    ``model_id`` names the model (``folder``, ``fingerprint``) and its calibrated threshold (``floor``):
    stored thresholds are used only with the model they were computed with (:func:`matches`)."""
    mats = repetition_matrices(template, model, settings.min_hand_share)
    loo = {a: leave_one_out(m, settings.combine) if len(m) >= 2 else np.zeros(0) for a, m in mats.items()}
    ths = loo_thresholds(loo, settings.false_alarm_rate, model_id["floor"])
    return {
        **model_id,
        "false_alarm_rate": settings.false_alarm_rate,
        "combine": settings.combine,
        "min_hand_share": settings.min_hand_share,
        "pairing": PAIRING,
        "bound": BOUND,
        "repetitions": len(template.repetitions),
        "actions": {str(a): t.to_json() for a, t in ths.items()},
    }


def matches(stored: dict | None, settings: ScoreSettings, model_id: dict) -> bool:
    """Whether stored thresholds were computed with this model, false-alarm rate, combination, hand
    share, pairing (:data:`PAIRING`) and bound (:data:`BOUND`)."""
    if not stored:
        return False
    same = stored.get("fingerprint") == model_id["fingerprint"] and stored.get("floor") == model_id.get("floor")
    same = same and stored.get("pairing") == PAIRING and stored.get("bound") == BOUND and stored.get("min_hand_share") == settings.min_hand_share
    return same and stored.get("false_alarm_rate") == settings.false_alarm_rate and stored.get("combine") == settings.combine


def from_record(record: dict) -> dict[int, ActionThreshold]:
    """``template.json``'s ``thresholds`` as :class:`ActionThreshold` per action id."""
    return {int(a): ActionThreshold(float(t["threshold"]), str(t["source"]), tuple(float(x) for x in t.get("loo", []))) for a, t in record["actions"].items()}


def describe(record: dict) -> list[str]:
    """``template.json``'s ``thresholds`` for ``asmcheck info``: one line, then one per action."""
    k = record["repetitions"]
    how = (
        f"from {k} good repetitions (leave-one-out) at a false-alarm rate of {record['false_alarm_rate']:g}, "
        f"{record['combine']} over the repetitions, one bound for the actions"
        if k >= 2
        else "the model's calibrated threshold (one repetition: no leave-one-out possible)"
    )
    lines = [f"  thresholds: {how}; floor {record['floor']:g} (model {record.get('folder')}, weights {record.get('fingerprint')})"]
    for a, t in sorted(record["actions"].items(), key=lambda kv: int(kv[0])):
        loo = ", ".join(f"{x:.3f}" for x in t.get("loo", []))
        lines.append(f"    action {a}: {t['threshold']:.4g} ({t['source']})" + (f"; leave-one-out similarities {loo}" if loo else ""))
    return lines
