"""``asmcheck template``: the standard templates other sessions' actions are compared with."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from asmcheck.commands.options import ProcedureOpt, SetOpt
from recorder.errors import AsmcheckError

app = typer.Typer(help="Standard templates: correct sessions whose actions the others are compared with.", no_args_is_help=True)

RECOMMENDED = 3  # repetitions: fewer give no leave-one-out thresholds worth the name


@app.command("add")
def template_add(
    sessions: Annotated[
        list[Path], typer.Argument(help="Analysed SESSION folders of correct assemblies, one repetition each (3 or more recommended).", show_default=False)
    ],
    templates: Annotated[Path | None, typer.Option(help="Templates folder (default: the procedure's templates.dir).", show_default=False)] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace the procedure's existing template (e.g. with better recordings).")] = False,
    procedure: ProcedureOpt = None,
    settings: SetOpt = None,
) -> None:
    """Register analysed, correct SESSIONs' actions as the standard template of their procedure, one repetition each.

    `asmcheck analyze` then scores every later session's actions against every repetition (the score step). With
    settings.score.model set, the actions' threshold is computed from the repetitions scored against each other
    (leave-one-out, at settings.score.false_alarm_rate, one bound pooled over the actions) and stored with the template; one repetition gives no
    leave-one-out, and the model's calibrated threshold is used. `asmcheck info` shows them.
    """
    from analysis.pipeline.runner import load_session_procedure
    from analysis.verdict.score import store_template_thresholds
    from analysis.verdict.templates import add_template
    from analysis.verdict.thresholds import describe
    from recorder.session import open_session

    procs = [load_session_procedure(open_session(s), procedure, settings or ()) for s in sessions]
    other = next((s for s, p in zip(sessions, procs) if p.name != procs[0].name), None)
    if other is not None:
        raise AsmcheckError(other, f"another procedure's session ({procs[sessions.index(other)].name!r}, not {procs[0].name!r})")
    proc = procs[0]
    t = add_template(sessions, proc, templates, force)
    sources = ", ".join(str(r.session) for r in t.repetitions)
    typer.echo(f"template for {proc.name!r}: {len(t.actions)} actions, {len(t.repetitions)} repetitions ({sources}); wrote {t.folder}")
    if len(t.repetitions) < RECOMMENDED:
        typer.echo(f"  note: {len(t.repetitions)} repetition(s); {RECOMMENDED} or more give each action a threshold from good repetitions")
    t = store_template_thresholds(t, proc)
    if t.thresholds is None:
        typer.echo("  thresholds: not computed (no settings.score.model); the score step computes them from the repetitions")
        return
    for line in describe(t.thresholds):
        typer.echo(line)
