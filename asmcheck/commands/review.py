"""``asmcheck review``: a SESSION's Rerun recording in the native or the web viewer, or saved to a file."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer

from asmcheck.commands.options import ForceOpt, ProcedureOpt, SessionArg, SetOpt, refuse_overwrite
from asmcheck.commands.progress import StepReporter


def review(
    session: SessionArg,
    serve: Annotated[
        bool, typer.Option("--serve", help="Serve the web viewer (not the native one) and print its URL, e.g. on a station without a display; Ctrl-C stops it.")
    ] = False,
    bind: Annotated[
        str, typer.Option(help="Address the web viewer and its data server listen on (loopback; 0.0.0.0 serves other computers too).")
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Data (gRPC) port for --serve; 0 picks a free one.")] = 0,
    web_port: Annotated[int, typer.Option(help="Web viewer (HTTP) port for --serve; 0 picks a free one.")] = 0,
    save: Annotated[
        Path | None, typer.Option(help="Only write the recording to this .rrd file (nothing is opened), e.g. to send it.", show_default=False)
    ] = None,
    force: ForceOpt = False,
    procedure: ProcedureOpt = None,
    settings: SetOpt = None,
) -> None:
    """Open a SESSION's Rerun recording (SESSION/analysis/review.rrd, written first if missing or out of date).

    The native viewer needs a display; `--serve` serves the web viewer on 127.0.0.1 and prints the URL to open; `--save PATH`
    writes the recording elsewhere and opens nothing.
    """
    if save is not None:
        _save(session, save, force, procedure, settings)
        return
    from analysis.pipeline.runner import run_pipeline
    from review import viewer
    from review.build import OUTPUT, STEP

    if serve:
        viewer.free_port(bind)  # an address this computer lacks is an error before the recording is written
    run_pipeline(session, steps=(STEP,), procedure_path=procedure, overrides=settings or (), reporter=StepReporter())
    rrd = Path(session) / "analysis" / OUTPUT
    if not serve:
        viewer.open_native(rrd)
        typer.echo(f"opened {rrd} in the Rerun viewer")
        return
    with _stop_signals_interrupt():
        server = viewer.serve(rrd, bind=bind, grpc_port=port, web_port=web_port)
        typer.echo(f"serving {rrd} on {bind}\nopen {server.url}\n(Ctrl-C stops)")
        try:
            server.process.wait()
        finally:
            server.stop()


@contextmanager
def _stop_signals_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM and SIGHUP (where the platform has it) interrupt as Ctrl-C (SIGINT) does,
    so that the server is stopped by the same cleanup; the previous handlers are restored after it."""

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signums = [signal.SIGTERM] + ([signal.SIGHUP] if hasattr(signal, "SIGHUP") else [])
    previous = {s: signal.signal(s, interrupt) for s in signums}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _save(session: Path, save: Path, force: bool, procedure: Path | None, settings: list[str] | None) -> None:
    """Write the session's recording to ``save`` (through a hidden temporary file beside it), naming any
    damaged segment it was written without."""
    from analysis.pipeline.runner import load_session_procedure
    from recorder.session import open_session
    from review.build import write_review

    refuse_overwrite(save, force)
    sess = open_session(session)
    tmp = save.with_name(f".{save.name}.incomplete")
    summary = write_review(sess, load_session_procedure(sess, procedure, settings or ()), tmp)
    tmp.replace(save)
    typer.echo(f"wrote {save}: {save.stat().st_size / 1e6:.1f} MB; logged: {', '.join(summary.logged)}")
    for damage in summary.damaged:
        typer.echo(f"  {damage.message}")
