"""``asmcheck template``: the standard templates other sessions' actions are compared with."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from asmcheck.commands.options import ProcedureOpt, SessionArg, SetOpt

app = typer.Typer(help="Standard templates: correct sessions whose actions the others are compared with.", no_args_is_help=True)


@app.command("add")
def template_add(
    session: SessionArg,
    templates: Annotated[Path | None, typer.Option(help="Templates folder (default: the procedure's templates.dir).", show_default=False)] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace the procedure's existing template (e.g. with a better recording).")] = False,
    procedure: ProcedureOpt = None,
    settings: SetOpt = None,
) -> None:
    """Register an analysed, correct SESSION's actions as the standard template of its procedure.

    `asmcheck analyze` then scores every later session's actions against it (the score step).
    """
    from analysis.pipeline.runner import load_session_procedure
    from analysis.verdict.templates import add_template
    from recorder.session import open_session

    proc = load_session_procedure(open_session(session), procedure, settings or ())
    t = add_template(session, proc, templates, force)
    typer.echo(f"template for {proc.name!r}: {len(t.actions)} actions from {t.session}; wrote {t.folder}")
