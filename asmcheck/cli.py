"""The ``asmcheck`` command line: the root app, its global options and the entry point.

Each command group is a module of :mod:`asmcheck.commands`, registered here. Heavy imports (torch,
ultralytics, mediapipe, rerun) happen inside the commands that need them, so ``asmcheck --help``
and the recorder stay light. Errors derived from :class:`recorder.errors.AsmcheckError` become one
line on stderr and exit code 2 in :func:`main`, and only there (also when raised in a worker process:
they pickle), as does an ``OSError`` about a file (e.g. an output folder that is read-only: the line
names the file); ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import logging
import sys
from typing import Annotated

import typer

from asmcheck.commands import bench, calibrate, simulate, template, train
from asmcheck.commands import eval as evaluate
from asmcheck.commands.analyze import analyze
from asmcheck.commands.demo import demo
from asmcheck.commands.info import info
from asmcheck.commands.io import export_keypoints, import_session
from asmcheck.commands.onboard import onboard, tune
from asmcheck.commands.options import ManyValuesCommand
from asmcheck.commands.record import record
from asmcheck.commands.review import review
from recorder.errors import AsmcheckError

app = typer.Typer(
    name="asmcheck",
    help="Check manual assembly work at a station: record synchronised camera streams, analyse them "
    "(3D hand keypoints, assembly stages, action similarity, verdict) and review the result in Rerun.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    rich_markup_mode="markdown",  # a docstring's paragraphs flow to the terminal's width; `code` in backticks
    context_settings={"help_option_names": ["-h", "--help"]},
)

_state = {"debug": False}


@app.callback()
def _root(
    debug: Annotated[bool, typer.Option("--debug", help="Show the full traceback of an error.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log progress details.")] = False,
) -> None:
    _state["debug"] = debug
    logging.basicConfig(
        level=logging.DEBUG if debug else logging.INFO if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


app.command("info")(info)
app.command("demo")(demo)
app.command("record")(record)
app.command("analyze")(analyze)
app.command("review")(review)
app.command("onboard", cls=ManyValuesCommand)(onboard)
app.command("tune", cls=ManyValuesCommand)(tune)
app.add_typer(simulate.app, name="simulate")
app.add_typer(calibrate.app, name="calibrate")
app.add_typer(template.app, name="template")
app.add_typer(train.app, name="train")
app.add_typer(evaluate.app, name="eval")
app.add_typer(bench.app, name="bench")
app.command("import")(import_session)
app.command("export")(export_keypoints)


def main() -> None:
    """Console-script entry point: runs the app and turns AsmcheckError, or an OSError naming a file, into one line
    on stderr and exit code 2; Ctrl-C says "interrupted" and exits 130."""
    try:
        app()
    except AsmcheckError as exc:
        if _state["debug"]:
            raise
        typer.echo(f"asmcheck: error: {exc.message}", err=True)
        sys.exit(exc.exit_code)
    except OSError as exc:
        if _state["debug"] or exc.filename is None:
            raise
        typer.echo(f"asmcheck: error: {exc.filename}: {exc.strerror or exc}", err=True)
        sys.exit(AsmcheckError.exit_code)
    except SystemExit as exc:
        if exc.code == 130 and _from_interrupt(exc):  # typer turns an interrupt in a command into a silent exit 130
            typer.echo("asmcheck: interrupted", err=True)
        raise
    except KeyboardInterrupt:
        typer.echo("asmcheck: interrupted", err=True)
        sys.exit(130)


def _from_interrupt(exc: BaseException) -> bool:
    """Whether a KeyboardInterrupt is among the exceptions that led to ``exc``."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, KeyboardInterrupt):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


if __name__ == "__main__":
    main()
