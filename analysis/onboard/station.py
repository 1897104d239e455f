"""From guided, correct recordings to a working check of a new product (``asmcheck onboard``).

The recordings are split by order, never by frame: the first ``n - h`` train the stage models (the
last of them validates), the last ``h = max(2, round(n / 4))`` are held out, their first half tunes
the settings and the second half reports them beside the procedure's own (no session both tunes
and reports). Phases, each recorded in ``STATION/onboard.json`` once done, so a run that stopped
resumes at the first phase not done:

1. ``stages``: train the stage models (``STATION/stages``) on the training recordings' labels
   (an engineer's ``stage_labels.csv``, else those the guided recording derived).
2. ``tune``: :func:`analysis.onboard.tuning.tune` on the tuning recordings (study in
   ``STATION/tuning.sqlite3``), within what is left of the time budget.
3. ``report``: the tuned settings and the procedure's own on the reporting recordings.
4. ``templates``: the training recordings analysed with the tuned settings; those analysed as a
   correct assembly (the template's own checks) are registered as the template
   (``STATION/templates``), the actions' threshold from their leave-one-out similarities; the
   others are listed as left out.
5. ``procedure``: ``STATION/procedure.toml``, the procedure with the models, templates and tuned
   settings, so that ``asmcheck analyze SESSION -p STATION/procedure.toml`` needs no ``--set``; and
   ``STATION/report.md``, what was chosen and why, with the time of every phase.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from analysis.onboard.tuning import SPACE, caches_for, overrides, score, tune
from analysis.pipeline.runner import run_pipeline
from recorder.config import Procedure, load_procedure, procedure_to_toml
from recorder.errors import AsmcheckError

logger = logging.getLogger(__name__)

STATE = "onboard.json"
PHASES = ("stages", "tune", "report", "templates", "procedure")
MIN_SESSIONS, MAX_SESSIONS = 5, 20


@dataclass(frozen=True)
class OnboardOptions:
    """What ``asmcheck onboard`` was asked for (recorded in ``onboard.json``: a resumed run must ask the same)."""

    mode: str = "single"
    epochs: int | None = None
    imgsz: int = 128
    stride: int = 3
    trials: int = 20
    budget_s: float | None = None
    seed: int = 0
    similarity: str = ""
    weights: str = ""  # a stage network state dict the models start from ("": ultralytics' untrained yaml)


def split(sessions: Sequence[Path]) -> dict[str, list[Path]]:
    """The recordings by role: ``train`` (stage models and the template), ``tune`` and ``report``."""
    n = len(sessions)
    h = max(2, round(n / 4))
    held = list(sessions[n - h :])
    return {"train": list(sessions[: n - h]), "tune": held[: (h + 1) // 2], "report": held[(h + 1) // 2 :]}


def check_sessions(sessions: Sequence[Path]) -> None:
    """Refuse too few or too many recordings, or one named twice, before anything is written."""
    if not MIN_SESSIONS <= len(sessions) <= MAX_SESSIONS:
        raise AsmcheckError(None, f"--sessions: expected {MIN_SESSIONS} to {MAX_SESSIONS} guided, correct recordings, got {len(sessions)}")
    seen = [Path(s).resolve() for s in sessions]
    twice = sorted({str(s) for s in seen if seen.count(s) > 1})
    if twice:
        raise AsmcheckError(None, f"--sessions: named twice: {', '.join(twice)}")


def _read_state(path: Path) -> dict[str, Any]:
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise AsmcheckError(path, f"cannot be read ({exc}); remove it to start the onboarding again") from None


def _write_state(path: Path, state: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(state, indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)


def station_overrides(out: Path, options: OnboardOptions, values: dict[str, Any] | None) -> tuple[str, ...]:
    """The ``--set`` lines of the station: its models and templates, and the tuned values where given."""
    lines = [f"settings.stages.models={json.dumps(str((out / 'stages').resolve()))}", f"templates.dir={json.dumps(str((out / 'templates').resolve()))}"]
    if options.similarity:
        lines.append(f"settings.score.model={json.dumps(str(Path(options.similarity).resolve()))}")
    return (*lines, *(overrides(values) if values else ()))


def onboard(
    sessions: Sequence[Path],
    out: Path,
    procedure_path: Path | None,
    options: OnboardOptions,
    say: Callable[[str], None] = logger.info,
    workers: int | None = None,
) -> dict[str, Any]:
    """Run every phase not done yet (see the module docstring); returns the state of ``STATION/onboard.json``."""
    sessions = [Path(s).resolve() for s in sessions]
    check_sessions(sessions)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / STATE
    asked = {"sessions": [str(s) for s in sessions], "procedure": None if procedure_path is None else str(Path(procedure_path).resolve()), **asdict(options)}
    asked.pop("budget_s")
    state = _read_state(state_path)
    if state and state.get("asked") != asked:
        raise AsmcheckError(state_path, "records an onboarding of other recordings or options; give another --out or the same options")
    state = state or {"asked": asked, "phases": {}}
    procedure = load_procedure(procedure_path) if procedure_path is not None else _session_procedure(sessions[0])
    roles = split(sessions)
    state["split"] = {k: [str(p) for p in v] for k, v in roles.items()}
    start = time.perf_counter()
    spent = sum(p.get("seconds", 0.0) for p in state["phases"].values())

    def left() -> float | None:
        return None if options.budget_s is None else options.budget_s - spent - (time.perf_counter() - start)

    for phase in PHASES:
        if phase in state["phases"]:
            say(f"{phase}: done ({state['phases'][phase]['seconds']:.0f} s), kept")
            continue
        t0 = time.perf_counter()
        say(f"{phase} ...")
        result = PHASE_RUN[phase](out, procedure, procedure_path, roles, options, state, left, say, workers)
        state["phases"][phase] = {"seconds": round(time.perf_counter() - t0, 1), **result}
        _write_state(state_path, state)
        say(f"{phase}: {state['phases'][phase]['seconds']:.0f} s")
    return state


def _session_procedure(session: Path) -> Procedure:
    from recorder.session import open_session

    return open_session(session).procedure(())


def _stages(out: Path, procedure: Procedure, procedure_path, roles, options: OnboardOptions, state, left, say, workers) -> dict:
    from analysis.stages.training import train_stage_models

    folder = out / "stages"
    if folder.exists():
        shutil.rmtree(folder)  # a training that stopped half-way: trained again
    weights = Path(options.weights) if options.weights else None
    manifest = train_stage_models(
        roles["train"], folder, procedure, options.mode, 1, options.epochs, options.imgsz, options.stride, weights=weights, seed=options.seed
    )
    kept = ("stages", "val_top1", "val_map50")
    return {"models": str(folder.resolve()), "cells": {c: {k: v for k, v in i.items() if k in kept} for c, i in manifest["cells"].items()}}


def _tune(out: Path, procedure: Procedure, procedure_path, roles, options: OnboardOptions, state, left, say, workers) -> dict:
    budget = left()
    if budget is not None:
        budget = max(60.0, 0.6 * budget)  # the rest: the report and the template's analyses
    return tune(
        roles["tune"], procedure, procedure_path, out / "stages", out / "tuning.sqlite3", options.trials, budget, options.seed, say=say, workers=workers
    )


def _report(out: Path, procedure: Procedure, procedure_path, roles, options: OnboardOptions, state, left, say, workers) -> dict:
    tuned = state["phases"]["tune"]
    caches = caches_for(roles["report"], procedure, procedure_path, out / "stages", workers)
    rows = {}
    for name, values in (("defaults", tuned["defaults"]["values"]), ("tuned", tuned["values"])):
        result, per = score(caches, procedure, procedure_path, values, workers)
        rows[name] = {"timeline_accuracy": result.timeline_accuracy, "hand_coverage": result.hand_coverage, "objective": result.objective, "sessions": per}
        say(f"  {name} on {len(caches)} reporting recordings: timeline accuracy {result.timeline_accuracy:.4f}, hand coverage {result.hand_coverage:.4f}")
    return rows


def _templates(out: Path, procedure: Procedure, procedure_path, roles, options: OnboardOptions, state, left, say, workers) -> dict:
    from analysis.verdict.score import store_template_thresholds
    from analysis.verdict.templates import add_template

    lines = station_overrides(out, options, state["phases"]["tune"]["values"])
    proc = load_procedure(procedure_path, lines) if procedure_path is not None else _session_procedure_with(roles["train"][0], lines)
    usable, skipped = [], {}
    for s in roles["train"]:
        run_pipeline(s, procedure_path=procedure_path, overrides=lines, workers=workers)
        try:
            add_template([s], proc, root=out / "template-check", force=True)  # the template's own checks, one recording at a time
            usable.append(s)
            say(f"  analysed {s.name}: a correct assembly")
        except AsmcheckError as exc:
            skipped[s.name] = exc.problem
            say(f"  analysed {s.name}: left out of the template ({exc.problem})")
    shutil.rmtree(out / "template-check", ignore_errors=True)
    if not usable:
        raise AsmcheckError(
            out,
            "no training recording was analysed as a correct assembly, so there is no template: train the stage models longer (--epochs), "
            "start them from the shipped stage classifier (--weights asmcheck/models/stages/model_0.pt) or record more",
        )
    t = store_template_thresholds(add_template(usable, proc, force=True), proc)
    thresholds = None if t.thresholds is None else {a: v["threshold"] for a, v in t.thresholds["actions"].items()}
    return {"folder": str(t.folder), "repetitions": len(t.repetitions), "left_out": skipped, "thresholds": thresholds}


def _session_procedure_with(session: Path, lines: Sequence[str]) -> Procedure:
    from recorder.session import open_session

    return open_session(session).procedure(lines)


def _procedure(out: Path, procedure: Procedure, procedure_path, roles, options: OnboardOptions, state, left, say, workers) -> dict:
    from recorder.config import procedure_from_dict, read_toml

    lines = station_overrides(out, options, state["phases"]["tune"]["values"])
    if procedure_path is not None:
        final = procedure_from_dict(read_toml(procedure_path), procedure_path, lines)
    else:
        final = _session_procedure_with(roles["train"][0], lines)
    path = out / "procedure.toml"
    header = f"# written by `asmcheck onboard` from {len(state['asked']['sessions'])} recordings; {out / 'report.md'} says what it chose and why\n"
    path.write_text(header + procedure_to_toml(final), encoding="utf-8")
    load_procedure(path)  # what was written reads back
    (out / "report.md").write_text(report_text(state, path), encoding="utf-8")
    return {"procedure": str(path.resolve())}


PHASE_RUN = {"stages": _stages, "tune": _tune, "report": _report, "templates": _templates, "procedure": _procedure}


def _fmt(v: Any) -> str:
    return f"{v:.4f}" if isinstance(v, float) and math.isfinite(v) else str(v)


def _kept_because(objective_with_own: float | None) -> str:
    """Why a tuned setting stayed: the objective with the procedure's own value, or none scored in the budget."""
    return "not tried: the budget ran out" if objective_with_own is None else f"{_fmt(objective_with_own)} with the procedure's own"


def report_text(state: dict[str, Any], procedure_path: Path) -> str:
    """``report.md``: the split, every phase's time, the tuned settings beside the procedure's own, and the figures."""
    ph, split_ = state["phases"], state["split"]
    tuned = ph["tune"]
    lines = [
        "# Onboarding report",
        "",
        f"Procedure written: `{procedure_path}`; analyse with `asmcheck analyze SESSION -p {procedure_path}`.",
        "",
        "## Recordings",
        "",
        *(f"- {role}: " + ", ".join(Path(p).name for p in paths) for role, paths in split_.items()),
        "",
        "## Phases",
        "",
        "| phase | seconds |",
        "|---|---|",
        *(f"| {name} | {p['seconds']:.0f} |" for name, p in ph.items()),
        "",
        f"## Settings ({tuned['trials']} optuna trials on the tuning recordings; study `{tuned['study']['name']}` in `{tuned['study']['storage']}`)",
        "",
        "The objective: the mean of the stage timeline accuracy and the 3D hand coverage on the tuning recordings; the first trial was the "
        "procedure's own settings, so the choice is never worse than them there.",
        "",
        "| setting | procedure's own | tuned |",
        "|---|---|---|",
        *(f"| settings.{k} | {_fmt(tuned['defaults']['values'][k])} | {_fmt(tuned['values'][k])} |" for k in SPACE),
        f"| objective (tuning recordings) | {_fmt(tuned['defaults']['objective'])} | {_fmt(tuned['objective'])} |",
    ]
    tried = tuned.get("put_back", {})
    if tried:
        back = [f"settings.{k} (the best trial's {_fmt(t['tuned'])})" for k, t in tried.items() if t["put_back"]]
        kept = [f"settings.{k} ({_kept_because(t['objective_with_own'])})" for k, t in tried.items() if not t["put_back"]]
        lines += [
            "",
            f"Each setting the best trial (number {tuned['best_trial']['number']}, objective {_fmt(tuned['best_trial']['objective'])}) changed was put back "
            "to the procedure's own value where that did not lower the objective: a tuned value stays only where the tuning recordings show it helps, "
            "or where the budget left no time to score it with the procedure's own value.",
            "",
            "- put back: " + (", ".join(back) or "none"),
            "- kept: " + (", ".join(kept) or "none"),
        ]
    if "report" in ph:
        r = ph["report"]
        lines += [
            "",
            "## On the reporting recordings (used neither to train nor to tune)",
            "",
            "| | timeline accuracy | hand coverage |",
            "|---|---|---|",
            *(f"| {name} | {_fmt(r[name]['timeline_accuracy'])} | {_fmt(r[name]['hand_coverage'])} |" for name in ("defaults", "tuned")),
        ]
    if "templates" in ph:
        t = ph["templates"]
        lines += ["", f"## Template: {t['repetitions']} repetitions in `{t['folder']}`", "", f"Thresholds per action: {t['thresholds']}"]
    return "\n".join(lines) + "\n"
