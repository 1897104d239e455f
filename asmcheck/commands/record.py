"""``asmcheck record``: a session at the station, and what watches it while it runs.

The command parses and checks its options, builds the recorder's options, its sources and its
observers (live analysis, live view, calibration capture), runs the recorder and reports the
written session. Each observer is built by a function of its own.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from asmcheck.commands.options import Deviation, NewSessionArg, ProcedureOpt, RigOpt
from recorder.errors import AsmcheckError


def record(
    session: NewSessionArg,
    source: Annotated[
        str,
        typer.Option(
            help="sim (the simulated station, live: try the station without hardware) | replay:SESSION (a recorded session as a live "
            "source: repeat a recording's conditions) | devices, e.g. kinect,webcam:0,webcam:1: kinect[:INDEX], orbbec[:SERIAL] "
            "(Femto Bolt / Mega), realsense[:SERIAL] (D4xx), webcam:N; DEVICE=CAMERA names the rig camera."
        ),
    ] = "sim",
    duration: Annotated[
        float | None, typer.Option(help="Stop after this many seconds (default: when stopped or the assembly is complete).", show_default=False)
    ] = None,
    no_guidance: Annotated[bool, typer.Option("--no-guidance", help="Record unattended: no prompts, no keys (tests, unattended stations).")] = False,
    live: Annotated[
        bool, typer.Option(help="Live analysis on a decimated stream: the hand entering an area and stage changes move the prompts on (no Enter needed).")
    ] = False,
    stage_models: Annotated[
        Path | None, typer.Option(help="With --live: stage models (from `asmcheck train stages`) for live stage changes.", show_default=False)
    ] = None,
    rerun: Annotated[
        bool, typer.Option("--rerun", help="Stream the views, prompts and live stage to a Rerun viewer on loopback (connects to one, or starts one).")
    ] = False,
    rerun_port: Annotated[int, typer.Option(help="Port of the live Rerun viewer.")] = 9876,
    rerun_bind: Annotated[str, typer.Option(help="Address a started viewer listens on (loopback; 0.0.0.0 lets another computer watch).")] = "127.0.0.1",
    calibration: Annotated[
        bool,
        typer.Option(
            "--calibration", help="Calibration capture: also save a still chessboard set to `SESSION/captures/<camera>/` (what `asmcheck calibrate` reads)."
        ),
    ] = False,
    pattern: Annotated[str, typer.Option(help="With --calibration: inner corners of the board, COLSxROWS.")] = "9x6",
    board_views: Annotated[
        int | None, typer.Option(help="With --calibration: views that must see the board for a capture (default: all).", show_default=False)
    ] = None,
    fps: Annotated[float, typer.Option(help="Frame rate of the devices.")] = 30.0,
    scale: Annotated[
        float | None,
        typer.Option(help="--source sim: image scale, 1 = full size (default 0.25: about 26 of 30 fps rendered live on a 2-core x86 CPU).", show_default=False),
    ] = None,
    seed: Annotated[int | None, typer.Option(help="--source sim: scene and noise randomness (default 0).", show_default=False)] = None,
    operator: Annotated[int | None, typer.Option(help="--source sim: simulated operator (default 0).", show_default=False)] = None,
    deviation: Annotated[
        Deviation | None, typer.Option(help="--source sim: the operator's deviation from the procedure (default none).", show_default=False)
    ] = None,
    loop: Annotated[bool, typer.Option(help="--source sim or replay: start again at the end (for long runs).")] = False,
    station: Annotated[str, typer.Option(help="Free text naming the station, stored in session.json.")] = "",
    min_free_mb: Annotated[float, typer.Option(help="Stop cleanly when free disk space falls below this (MB).")] = 500.0,
    queue_s: Annotated[float, typer.Option(help="Writer queue per stream, seconds of frames (a slow disk drops frames beyond it).")] = 0.5,
    depth_every: Annotated[
        int, typer.Option(help="Write every n-th depth frame (3: depth at 10 fps; `asmcheck bench record` measures what a station PC sustains without drops).")
    ] = 1,
    mjpeg_quality: Annotated[int, typer.Option(help="MJPEG quantiser of the colour streams (2 best .. 31 smallest).", min=2, max=31)] = 3,
    procedure: ProcedureOpt = None,
    rig: RigOpt = None,
) -> None:
    """Record a session at the station: synchronised streams to disk, operator prompts, optional live view.

    Start: with guidance at a terminal the cameras open first (a missing one is an error before
    anything is written) and Enter starts the recording; otherwise it starts at once. Stop: Ctrl-C,
    SIGTERM, q + Enter, --duration, or 3 s after "Assembly complete" (so the analysis sees the
    finished workpiece). With guidance and without --live, Enter moves the prompts on. Every way of
    stopping finalises the session; `asmcheck info SESSION` then shows its frame, drop and miss counts. Exit code 0 when the session is complete, 1 when not.
    """
    from recorder.capture import Recorder
    from recorder.config import load_procedure
    from recorder.rig import default_rig, load_rig
    from recorder.session import ensure_new_session_dir
    from recorder.sim.station import SimOptions
    from recorder.sources.build import build_sources

    ensure_new_session_dir(session)
    _check_options(source, live, stage_models, loop, scale=scale, seed=seed, operator=operator, deviation=deviation)
    guided = not no_guidance and not calibration
    proc = load_procedure(procedure)
    the_rig = default_rig() if rig is None else load_rig(rig)
    sim_options = SimOptions(
        seed=seed or 0, scale=0.25 if scale is None else scale, operator=operator or 0, deviation="none" if deviation is None else deviation.value, fps=fps
    )
    sources, rec_rig = build_sources(source, the_rig, fps=fps, sim_options=sim_options, procedure=proc, loop=loop)
    options = _record_options(
        rec_rig,
        duration=duration,
        min_free_mb=min_free_mb,
        queue_s=queue_s,
        station=station,
        calibration=calibration,
        depth_every=depth_every,
        mjpeg_quality=mjpeg_quality,
        guided=guided,
    )
    forward = _ForwardEvents()
    observers: list = []
    if calibration:
        observers.append(calibration_capture(session / "captures", rec_rig, pattern, board_views, forward))
    if live:
        observers.append(live_analysis(rec_rig, proc, stage_models, options.tap_fps, fps))
    viewer = None
    if rerun:
        view, viewer = live_view(rec_rig, proc, rerun_bind, rerun_port)
        observers.append(view)
    recorder = Recorder(session, sources, rec_rig, proc, options, guide=guided, observers=observers, on_event=print_event)
    forward.recorder = recorder
    try:
        written = run_recorder(recorder, guided=guided, live=live)
    finally:
        if viewer is not None and viewer.process is not None and viewer.web_url:
            viewer.stop()  # a headless web server started for the recording ends with it; a native window stays open
    _report(session, written, calibration)


def _check_options(source: str, live: bool, stage_models: Path | None, loop: bool, **sim: object) -> None:
    """Options that only apply to some sources or with --live: an error before anything opens."""
    sim_set = [f"--{name}" for name, value in sim.items() if value is not None]
    if sim_set and source != "sim":
        raise AsmcheckError(None, f"{', '.join(sim_set)}: only for --source sim")
    if stage_models is not None and not live:
        raise AsmcheckError(stage_models, "--stage-models needs --live")
    if loop and not (source == "sim" or source.startswith("replay:")):
        raise AsmcheckError(None, "--loop: only for --source sim or replay:SESSION")


def _record_options(
    rec_rig,
    *,
    duration: float | None,
    min_free_mb: float,
    queue_s: float,
    station: str,
    calibration: bool,
    depth_every: int,
    mjpeg_quality: int,
    guided: bool,
):
    """The recorder's options; depth streams of the rig's RGB-D cameras written every ``depth_every``-th frame."""
    from recorder.record_options import RecordOptions

    depth_streams = {f"{cam.name}_depth": depth_every for cam in rec_rig if cam.kind == "rgbd" and depth_every > 1}
    return RecordOptions(
        duration_s=duration,
        min_free_mb=min_free_mb,
        queue_s=queue_s,
        station=station,
        mode="calibration" if calibration else "assembly",
        stop_when_complete=not calibration,
        every=depth_streams,
        colour_quality=mjpeg_quality,
        wait_for_start=guided and _at_terminal(),
    )


def _at_terminal() -> bool:
    return sys.stdin is not None and sys.stdin.isatty()


def print_event(record) -> None:
    """The recorder's events the operator sees: prompts, faults, the start, the ready line and each calibration capture."""
    kind = record["kind"]
    if kind == "prompt":
        typer.secho(f">>> {record['text']}", bold=True)
    elif kind in ("fault", "fault_cleared"):
        typer.secho(f"asmcheck: {record['text']}", err=True, fg="yellow")
    elif kind == "start":
        typer.echo("recording: " + "; ".join(record["sources"]))
    elif kind == "ready":
        typer.secho(record["text"], bold=True)
    elif kind == "calibration_capture":
        typer.echo(f"calibration capture {record['index']}: {', '.join(record['views'])}")


class _ForwardEvents:
    """Logs a calibration capture as a recorder event; the capture is built before the recorder it reports to."""

    recorder = None

    def __call__(self, index: int, views) -> None:
        self.recorder.event("calibration_capture", index=index, views=list(views))


def calibration_capture(folder: Path, rec_rig, pattern: str, board_views: int | None, on_capture):
    """The observer that saves still chessboard sets of every colour view to ``folder/<camera>/``."""
    from recorder.calibration_capture import CalibrationCapture
    from recorder.sim.calibration import parse_pattern

    colour = {cam.name: cam.name for cam in rec_rig}
    return CalibrationCapture(folder, colour, parse_pattern(pattern), board_views, on_capture=on_capture)


def live_analysis(rec_rig, proc, stage_models: Path | None, tap_fps: float, fps: float):
    """The observer that analyses a decimated stream live (hand in an area, stage changes) and moves the prompts on."""
    from analysis.pipeline.live_analysis import LiveAnalysis

    return LiveAnalysis(rec_rig, proc, stage_models=stage_models, tap_fps=tap_fps, fps=fps)


def live_view(rec_rig, proc, bind: str, port: int):
    """The observer that streams views, prompts and the live stage to a Rerun viewer, and that viewer."""
    from review.live_view import LiveView, start_viewer

    viewer = start_viewer(bind, port)
    if viewer.web_url:
        typer.echo(f"live view: open {viewer.web_url}")
    return LiveView(rec_rig, proc, url=viewer.url), viewer


def run_recorder(recorder, *, guided: bool, live: bool):
    """Run ``recorder`` until it stops: SIGTERM and Ctrl-C stop it, and with guidance so do the terminal keys.

    Returns what the recorder returns: the written session, or None when it stopped before the start.
    """
    import signal

    from recorder.terminal_keys import TerminalKeys

    signal.signal(signal.SIGTERM, lambda *_: recorder.stop("SIGTERM"))
    signal.signal(signal.SIGINT, lambda *_: recorder.stop("Ctrl-C"))
    if guided:
        if _at_terminal():
            typer.echo("Enter: next prompt   q + Enter: stop   Ctrl-C: stop" if not live else "q + Enter: stop   Ctrl-C: stop")
        TerminalKeys(recorder, sys.stdin).start()
    return recorder.run()


def _report(session: Path, written, calibration: bool) -> None:
    """The written session's summary; exit code 1 when it is incomplete."""
    from recorder.session import open_session
    from recorder.session_summary import session_summary

    if written is None:
        typer.echo("stopped before the start: nothing was recorded")
        return
    info_session = open_session(session)
    typer.echo("\n".join(session_summary(info_session)))
    if calibration:
        typer.echo(f"calibrate with: asmcheck calibrate {session / 'captures'}")
    if not info_session.complete:
        raise typer.Exit(1)
