"""Tuning the settings that matter on labelled sessions, with optuna (``asmcheck tune``, ``asmcheck onboard``).

The search space (:data:`SPACE`): MediaPipe's three confidences, the fusion's depth weight lambda,
the smoothing window, ``N_stable``, the consensus rule and the stage decimation ``every``. A trial
is scored on the tuning sessions as the mean of the stage timeline accuracy and the 3D hand
coverage (:mod:`analysis.onboard.measure`). The first trial is the procedure's own settings, so the
best is never worse than them on the tuning sessions; TPE (seeded) proposes the rest. The study is
kept in SQLite (optuna's own storage), so a tuning resumes where it stopped and optuna's tools
(``optuna-dashboard``, ``optuna.load_study``) read it.

A few tuning sessions leave many settings without effect (a timeline already right with any
``N_stable``), and the best trial then carries whatever values TPE drew for them. So each setting
of the best trial is put back to the procedure's own value, one at a time in :data:`SPACE` order,
wherever that does not lower the objective (:func:`keep_what_matters`): a tuned value stays only
where the tuning sessions show it helps. Each hand setting tried so is scored again, about as long as
a trial. With a time budget the trials stop while one more and the scorings of the best trial's hand
settings still fit (:func:`stop_in_time`), and a hand setting whose scoring would no longer fit keeps
its tuned value untried (the best trial's value, which the tuning sessions chose).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from analysis.onboard.measure import StageCache, hand_coverage, stage_cache, stage_settings, timeline_accuracy
from analysis.stages.models import StageModels
from recorder.config import Procedure
from recorder.errors import AsmcheckError

logger = logging.getLogger(__name__)

#: setting key (under ``settings.``): ("float", lo, hi) | ("int", lo, hi) | ("choice", options)
SPACE: dict[str, tuple] = {
    "keypoints.detection_confidence": ("float", 0.1, 0.9),
    "keypoints.presence_confidence": ("float", 0.1, 0.9),
    "keypoints.tracking_confidence": ("float", 0.1, 0.9),
    "fusion.depth_weight": ("float", 0.0, 1.0),
    "smoothing.window": ("int", 1, 9),
    "stages.n_stable": ("int", 3, 20),
    "stages.consensus": ("choice", ("all", "majority", "mean")),
    "stages.every": ("int", 1, 4),
}
HAND_KEYS = tuple(k for k in SPACE if not k.startswith("stages."))
STAGE_KEYS = tuple(k for k in SPACE if k.startswith("stages."))


@dataclass(frozen=True)
class Score:
    """A setting's figures on some sessions: the mean stage timeline accuracy and 3D hand coverage, and their mean (the objective)."""

    timeline_accuracy: float
    hand_coverage: float

    @property
    def objective(self) -> float:
        return 0.5 * (self.timeline_accuracy + self.hand_coverage)


def current_values(procedure: Procedure) -> dict[str, Any]:
    """The procedure's own value of every tuned setting."""
    out = {}
    for key in SPACE:
        group, name = key.split(".")
        out[key] = getattr(getattr(procedure.settings, group), name)
    return out


def overrides(values: dict[str, Any], keys: Sequence[str] = tuple(SPACE)) -> tuple[str, ...]:
    """``--set`` lines of ``values`` (the keys among ``keys``)."""
    return tuple(f"settings.{k}={json.dumps(values[k])}" for k in keys)


def suggest(trial: Any) -> dict[str, Any]:
    """One point of :data:`SPACE` from an optuna trial."""
    out: dict[str, Any] = {}
    for key, spec in SPACE.items():
        if spec[0] == "float":
            out[key] = round(trial.suggest_float(key, spec[1], spec[2]), 4)
        elif spec[0] == "int":
            out[key] = trial.suggest_int(key, spec[1], spec[2])
        else:
            out[key] = trial.suggest_categorical(key, list(spec[1]))
    return out


def timeline_scores(caches: Sequence[StageCache], procedure: Procedure, values: dict[str, Any]) -> list[float]:
    """Each cached session's stage timeline accuracy with the stage settings of ``values``."""
    stages = stage_settings(procedure, {k.split(".")[1]: values[k] for k in STAGE_KEYS})
    return [timeline_accuracy(cache, stages) for cache in caches]


def coverage_scores(caches: Sequence[StageCache], procedure_path: Path | None, values: dict[str, Any], workers: int | None = None) -> list[float]:
    """Each cached session's 3D hand coverage with the hand settings of ``values`` (the hand steps run again)."""
    return [hand_coverage(cache.session, procedure_path, overrides(values, HAND_KEYS), workers) for cache in caches]


def score(
    caches: Sequence[StageCache], procedure: Procedure, procedure_path: Path | None, values: dict[str, Any], workers: int | None = None
) -> tuple[Score, list[dict]]:
    """``values`` scored on the cached sessions: the means, and each session's figures."""
    acc, cov = timeline_scores(caches, procedure, values), coverage_scores(caches, procedure_path, values, workers)
    rows = [{"session": str(c.session), "timeline_accuracy": a, "hand_coverage": h} for c, a, h in zip(caches, acc, cov, strict=True)]
    return Score(float(np.nanmean(acc)), float(np.nanmean(cov))), rows


def keep_what_matters(
    caches: Sequence[StageCache],
    procedure: Procedure,
    procedure_path: Path | None,
    best: dict[str, Any],
    best_score: Score,
    own: dict[str, Any],
    say: Callable[[str], None] = logger.info,
    workers: int | None = None,
    deadline: float | None = None,
    scoring_s: float = 0.0,
    clock: Callable[[], float] = time.perf_counter,
) -> tuple[dict[str, Any], Score, dict[str, dict[str, Any]]]:
    """``best`` with each setting put back to ``own`` (the procedure's value) where the objective on the
    cached sessions does not drop; returns the values, their score, and per setting the best trial
    changed its tuned value, the objective with the procedure's own (``None``: not scored) and whether
    it was put back. With a ``deadline`` (a ``clock`` reading, s), a hand setting is scored again only
    while a scoring of ``scoring_s`` seconds still ends before it; otherwise its tuned value stays."""
    values, current, tried = dict(best), best_score, {}
    for key in SPACE:
        if values[key] == own[key]:
            continue
        candidate = {**values, key: own[key]}
        if key in HAND_KEYS and deadline is not None and clock() + scoring_s > deadline:
            tried[key] = {"tuned": values[key], "objective_with_own": None, "put_back": False}
            say(f"  settings.{key}: {values[key]!r} kept, not scored with the procedure's own {own[key]!r} (the budget ran out)")
            continue
        if key in STAGE_KEYS:  # the hand steps do not read it: only the timeline is scored again
            result = Score(float(np.nanmean(timeline_scores(caches, procedure, candidate))), current.hand_coverage)
        else:  # a hand setting: the stage timeline stays
            result = Score(current.timeline_accuracy, float(np.nanmean(coverage_scores(caches, procedure_path, candidate, workers))))
        back = result.objective >= current.objective
        tried[key] = {"tuned": values[key], "objective_with_own": result.objective, "put_back": back}
        kept = "put back to the procedure's own" if back else f"{values[key]!r} kept (objective {result.objective:.4f} with the procedure's own"
        say(f"  settings.{key}: {kept} {own[key]!r}" + ("" if back else ")"))
        if back:
            values, current = candidate, result
    return values, current, tried


def hand_changes(values: dict[str, Any], own: dict[str, Any]) -> int:
    """How many hand settings (:data:`HAND_KEYS`) of ``values`` differ from ``own``: the scorings that
    :func:`keep_what_matters` runs for them."""
    return sum(values[k] != own[k] for k in HAND_KEYS)


def completed(study: Any) -> list[Any]:
    """The study's trials that completed (a failed one, e.g. of a NaN objective, has no value)."""
    from optuna.trial import TrialState

    return study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))


def stop_in_time(start: float, budget_s: float, own: dict[str, Any], clock: Callable[[], float] = time.perf_counter) -> Callable[[Any, Any], None]:
    """An optuna callback that stops the study after a trial when one more trial and a scoring of each
    hand setting the best trial so far changed from ``own`` (:func:`hand_changes`), each as long as the
    mean trial of this run, would end more than ``budget_s`` seconds after ``start`` (a ``clock``
    reading, s). The callback is made just before the trials start. (A later best may change more:
    :func:`keep_what_matters` then scores only those that still fit.)"""
    first, done = clock(), 0

    def callback(study: Any, trial: Any) -> None:
        nonlocal done
        done += 1
        now = clock()
        reserve = hand_changes(study.best_trial.user_attrs["values"], own) if completed(study) else 0  # no best yet: every trial so far failed
        if now - start + (now - first) / done * (1 + reserve) > budget_s:
            study.stop()

    return callback


def caches_for(sessions: Sequence[Path], procedure: Procedure, procedure_path: Path | None, models: Path, workers: int | None = None) -> list[StageCache]:
    """Every session's stage-model predictions on every frame set (:func:`analysis.onboard.measure.stage_cache`)."""
    loaded = StageModels(models)
    return [stage_cache(Path(s), procedure, procedure_path, loaded, workers) for s in sessions]


def open_study(storage: Path, name: str, seed: int) -> Any:
    """The optuna study ``name`` in the SQLite file ``storage`` (created, or loaded to resume)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage.parent.mkdir(parents=True, exist_ok=True)
    return optuna.create_study(
        study_name=name, storage=f"sqlite:///{storage.resolve()}", direction="maximize", sampler=optuna.samplers.TPESampler(seed=seed), load_if_exists=True
    )


def tune(
    sessions: Sequence[Path],
    procedure: Procedure,
    procedure_path: Path | None,
    models: Path,
    storage: Path,
    trials: int,
    budget_s: float | None,
    seed: int = 0,
    study_name: str = "asmcheck-tune",
    say: Callable[[str], None] = logger.info,
    workers: int | None = None,
) -> dict[str, Any]:
    """Search :data:`SPACE` on ``sessions`` (see the module docstring); return the best values and the study's record.

    ``trials``: the study's total (a resumed study runs only those still missing); ``budget_s``:
    the seconds the tuning may take, the caches and the settings put back included (:func:`stop_in_time`).
    """
    if not sessions:
        raise AsmcheckError(None, "tune: no sessions to tune on")
    if trials < 1:
        raise AsmcheckError(None, f"--trials {trials}: expected at least 1")
    start = time.perf_counter()
    say(f"tune: stage predictions of {len(sessions)} sessions ...")
    caches = caches_for(sessions, procedure, procedure_path, models, workers)
    study = open_study(storage, study_name, seed)
    done = completed(study)
    if not study.trials:
        study.enqueue_trial(current_values(procedure))

    def objective(trial: Any) -> float:
        values = suggest(trial)
        result, _ = score(caches, procedure, procedure_path, values, workers)
        trial.set_user_attr("values", values)
        trial.set_user_attr("timeline_accuracy", result.timeline_accuracy)
        trial.set_user_attr("hand_coverage", result.hand_coverage)
        say(f"  trial {trial.number}: timeline accuracy {result.timeline_accuracy:.4f}, hand coverage {result.hand_coverage:.4f}")
        return result.objective

    own = current_values(procedure)
    left = trials - len(done)
    if left > 0:
        timeout = None if budget_s is None else max(1.0, budget_s - (time.perf_counter() - start))
        callbacks = [] if budget_s is None else [stop_in_time(start, budget_s, own)]
        study.optimize(objective, n_trials=left, timeout=timeout, catch=(), callbacks=callbacks)
    complete = completed(study)
    if not complete:
        names = ", ".join(str(s) for s in sessions)
        raise AsmcheckError(
            None,
            f"tune: none of the {len(study.trials)} trials gave an objective on {names}: the stage timeline accuracy needs labelled frames "
            "(stage_labels.csv, or a guided recording's confirmations) and the hand coverage needs the guidance's recorded actions",
        )
    best = study.best_trial
    first = next(t for t in study.trials if t.number == 0)
    scoring_s = float(np.median([(t.datetime_complete - t.datetime_start).total_seconds() for t in complete]))  # a scoring: about a trial
    values, kept, tried = keep_what_matters(
        caches, procedure, procedure_path, best.user_attrs["values"], Score(best.user_attrs["timeline_accuracy"], best.user_attrs["hand_coverage"]),
        own, say, workers, deadline=None if budget_s is None else start + budget_s, scoring_s=scoring_s,
    )  # fmt: skip
    return {
        "values": values,
        "objective": kept.objective,
        "timeline_accuracy": kept.timeline_accuracy,
        "hand_coverage": kept.hand_coverage,
        "best_trial": {"number": best.number, "objective": best.value, "values": best.user_attrs["values"]},
        "put_back": tried,
        "defaults": {"objective": first.value, **first.user_attrs},
        "trials": len(complete),
        "study": {"storage": str(storage.resolve()), "name": study_name},
        "sessions": [str(s) for s in sessions],
        "seconds": round(time.perf_counter() - start, 1),
    }
