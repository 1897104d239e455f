"""The ``asmcheck`` command line: one root app; a thin layer over the library packages.

Heavy imports (torch, ultralytics, mediapipe, rerun) happen inside the commands that need them, so
``asmcheck --help`` and the recorder stay light. Errors derived from
:class:`recorder.errors.AsmcheckError` become one line on stderr and exit code 2 here, and only
here; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import logging
import sys
from importlib import metadata
from pathlib import Path
from typing import Annotated

import typer
from typer.core import TyperGroup

from recorder.errors import AsmcheckError

app = typer.Typer(
    name="asmcheck",
    help="Check manual assembly work at a station: record synchronised camera streams, analyse them "
    "(3D hand keypoints, assembly stages, action similarity, verdict) and review the result in Rerun.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)

_state = {"debug": False}

# --- options defined once, reused by every command --------------------------------------------
SessionArg = Annotated[Path, typer.Argument(help="SESSION folder (as written by `asmcheck record` or `asmcheck simulate`).", show_default=False)]
ProcedureOpt = Annotated[
    Path | None,
    typer.Option("--procedure", "-p", help="Procedure TOML file (default: the session's own, or the packaged default).", show_default=False),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override one setting, KEY=VALUE in TOML syntax, e.g. settings.fusion.depth_weight=0.3 (repeatable).", show_default=False),
]
ForceOpt = Annotated[bool, typer.Option("--force", help="Replace an existing output file (otherwise nothing is overwritten).")]
RigOpt = Annotated[Path | None, typer.Option("--rig", help="Rig calibration JSON (default: the packaged default rig).", show_default=False)]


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


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def _opencv_lines() -> list[str]:
    import cv2

    candidates = ("opencv-python-headless", "opencv-python", "opencv-contrib-python", "opencv-contrib-python-headless")
    dists = [d for d in candidates if _version(d) != "not installed"]
    gui = next((ln.split(":", 1)[1].strip() for ln in cv2.getBuildInformation().splitlines() if ln.strip().startswith("GUI:")), "?")
    lines = [f"  cv2             {cv2.__version__} from {', '.join(dists) or '?'} (GUI: {gui})"]
    if dists != ["opencv-python-headless"]:
        lines.append("  WARNING: expected only opencv-python-headless installed; rerun the setup (make setup)")
    return lines


@app.command()
def info(
    session: Annotated[Path | None, typer.Argument(help="Describe this SESSION folder instead of the installation.", show_default=False)] = None,
    procedure: ProcedureOpt = None,
    rig: RigOpt = None,
    settings: Annotated[list[str] | None, typer.Option("--set", help="Override one setting, KEY=VALUE (repeatable).", show_default=False)] = None,
) -> None:
    """Show the installation (versions, OpenCV build, rig, procedure, settings, analysis steps), or describe a SESSION.

    With a SESSION: its status and per-stream frame, drop and miss counts; exit code 0 when it is
    complete, 1 when it is incomplete (the writer died) or was aborted.
    """
    from recorder.config import load_procedure, settings_table
    from recorder.rig import default_rig_path, load_rig

    if session is not None:
        from recorder.session import open_session, session_summary

        opened = open_session(session)
        typer.echo("\n".join(session_summary(opened)))
        if not opened.complete:
            raise typer.Exit(1)
        return
    typer.echo(f"asmcheck {_version('asmcheck')}  (Python {sys.version.split()[0]}, {sys.platform})")
    typer.echo("packages:")
    for dist in ("numpy", "scipy", "av", "pyarrow", "typer", "rerun-sdk", "mediapipe", "ultralytics", "torch", "torchvision"):
        typer.echo(f"  {dist:<15} {_version(dist)}")
    kinect = _version("pyk4a")
    typer.echo(f"  {'pyk4a':<15} {kinect}" + ("  (extra [kinect]: Azure Kinect capture unavailable)" if kinect == "not installed" else ""))
    for line in _opencv_lines():
        typer.echo(line)
    from analysis.hands.hand_model import resolve

    try:
        typer.echo(f"hand model: {resolve().describe()}")
    except AsmcheckError as exc:
        typer.echo(f"hand model: none ({exc.message})")
    rig_path = default_rig_path() if rig is None else rig
    the_rig = load_rig(rig_path)
    typer.echo(f"rig: {rig_path}  (world = {the_rig.world_camera})")
    for cam in the_rig:
        c = cam.center_world
        typer.echo(
            f"  {cam.name:<8} {cam.kind:<4} {cam.width}x{cam.height}  fx {cam.K[0, 0]:.1f} fy {cam.K[1, 1]:.1f}  "
            f"centre ({c[0]:+.3f}, {c[1]:+.3f}, {c[2]:+.3f}) m"
        )
    proc = load_procedure(procedure, settings or ())
    typer.echo(f"procedure: {procedure or 'packaged default'}  {proc.name!r}")
    typer.echo(f"  stages:  {', '.join(f'{s.id} {s.name}' for s in proc.stages)}")
    for a in proc.actions:
        typer.echo(f"  action {a.id}: {a.name} ({a.motion}, area {a.area}, stage {a.from_stage} -> {a.to_stage})")
    typer.echo("settings:")
    for key, value, help_text in settings_table(proc.settings):
        typer.echo(f"  {key:<40} {value!r:<8} {help_text}")
    from analysis.pipeline.runner import STEPS

    typer.echo("analysis steps: " + " -> ".join(s.name for s in STEPS))


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Folder for the demo's sessions and templates (kept and reused by a later run).")] = Path("out/demo"),
    jobs: Annotated[int, typer.Option("--jobs", "-j", min=1, help="Sessions simulated and analysed at once.")] = 2,
    stage_models: Annotated[Path | None, typer.Option(help="Stage models folder (default: the shipped asmcheck/models/stages).", show_default=False)] = None,
    similarity_model: Annotated[
        Path | None,
        typer.Option(help="Similarity model folder (default: the shipped asmcheck/models/similarity, with its calibrated threshold).", show_default=False),
    ] = None,
) -> None:
    """The main job on the embedded default: simulate a station's sessions, register a template, analyse and judge every test
    session, and compare each verdict with the simulator's truth.

    Sessions: a correct one becomes the template, and six test sessions (one correct, one each with skip-stage, swap-order,
    rework, wrong-motion and incomplete) are analysed with `asmcheck analyze`'s steps. The models are the shipped ones
    (tools/make_demo_models.sh made them from other simulated sessions). Each test session's Rerun recording is
    OUT/<session>/analysis/review.rrd (`asmcheck review OUT/<session>`). Exit code 0 when it ran to the end.
    """
    from asmcheck.demo import SIMILARITY_MODEL, STAGE_MODELS, DemoConfig, run_demo

    config = DemoConfig(stage_models=stage_models or STAGE_MODELS, similarity_model=similarity_model or SIMILARITY_MODEL, jobs=jobs)
    result = run_demo(out, config, say=typer.echo, on_session=lambda r: typer.echo(f"  analysed {r.session.name}: {r.status}"))
    typer.echo("")
    typer.echo(f"{'session':<20} {'truth':<8} {'verdict':<10} {'matches':<8} reasons")
    for row in result.rows:
        c = row["check"]
        reasons = c["explained"] + [f"(not explained by the truth) {u}" for u in c["unexplained"]]
        detail = row["result"].detail if row["result"].status not in ("pass", "fail") else ""
        typer.echo(f"{row['session']:<20} {c['expected'].upper():<8} {c['verdict'].upper():<10} {'yes' if c['matches'] else 'NO':<8} {detail}")
        typer.echo(f"    truth: {row['truth']}")
        for r in reasons:
            typer.echo(f"    - {r}")
        typer.echo(f"    review: {row['rrd']}")
    typer.echo(f"verdicts matching the simulator's truth: {result.matching}/{len(result.rows)}; demo took {result.seconds / 60:.1f} min")
    typer.echo(f"open one in the viewer: asmcheck review {result.rows[0]['rrd'].parent.parent} (or --serve for the web viewer)")


@app.command()
def record(
    session: Annotated[Path, typer.Argument(help="New SESSION folder to record into (must not exist or be empty).", show_default=False)],
    source: Annotated[
        str,
        typer.Option(
            help="sim (the simulated station, live) | replay:SESSION (a recorded session as a live source) | devices, "
            "e.g. kinect,webcam:0,webcam:1 (webcam:N=CAMERA names the rig camera)."
        ),
    ] = "sim",
    duration: Annotated[
        float | None, typer.Option(help="Stop after this many seconds (default: when stopped or the assembly is complete).", show_default=False)
    ] = None,
    no_guidance: Annotated[bool, typer.Option("--no-guidance", help="Record unattended: no prompts, no keys (tests, unattended stations).")] = False,
    live: Annotated[bool, typer.Option(help="Live analysis on a decimated stream: the hand entering an area and stage changes move the prompts on.")] = False,
    stage_models: Annotated[
        Path | None, typer.Option(help="With --live: stage models (from `asmcheck train stages`) for live stage changes.", show_default=False)
    ] = None,
    rerun: Annotated[
        bool, typer.Option("--rerun", help="Stream the views, prompts and live stage to a Rerun viewer on loopback (connects to one, or starts one).")
    ] = False,
    rerun_port: Annotated[int, typer.Option(help="Port of the live Rerun viewer.")] = 9876,
    rerun_bind: Annotated[str, typer.Option(help="Address a started viewer listens on (loopback unless you ask).")] = "127.0.0.1",
    calibration: Annotated[
        bool,
        typer.Option(
            "--calibration", help="Calibration capture: also save a still chessboard set to SESSION/captures/<camera>/ (what `asmcheck calibrate` reads)."
        ),
    ] = False,
    pattern: Annotated[str, typer.Option(help="With --calibration: inner corners of the board, COLSxROWS.")] = "9x6",
    board_views: Annotated[int | None, typer.Option(help="With --calibration: views that must see the board (default: all).", show_default=False)] = None,
    fps: Annotated[float, typer.Option(help="Frame rate of the devices.")] = 30.0,
    scale: Annotated[
        float | None, typer.Option(help="--source sim: image scale, 1 = full size (default 0.25: about 26 of 30 fps rendered live here).", show_default=False)
    ] = None,
    seed: Annotated[int | None, typer.Option(help="--source sim: scene and noise randomness (default 0).", show_default=False)] = None,
    operator: Annotated[int | None, typer.Option(help="--source sim: simulated operator (default 0).", show_default=False)] = None,
    deviation: Annotated[
        str | None, typer.Option(help="--source sim: none (default) | skip-stage | swap-order | wrong-motion | incomplete | rework", show_default=False)
    ] = None,
    loop: Annotated[bool, typer.Option(help="--source sim or replay: start again at the end (for long runs).")] = False,
    station: Annotated[str, typer.Option(help="Free text naming the station, stored in session.json.")] = "",
    min_free_mb: Annotated[float, typer.Option(help="Stop cleanly when free disk space falls below this (MB).")] = 500.0,
    queue_s: Annotated[float, typer.Option(help="Writer queue per stream, seconds of frames (a slow disk drops frames beyond it).")] = 0.5,
    depth_every: Annotated[int, typer.Option(help="Write every n-th depth frame (2: depth at 15 fps, what this 2-core machine sustains at full size).")] = 1,
    mjpeg_quality: Annotated[int, typer.Option(help="MJPEG quantiser of the colour streams (2 best .. 31 smallest).", min=2, max=31)] = 3,
    procedure: ProcedureOpt = None,
    rig: RigOpt = None,
) -> None:
    """Record a session at the station: synchronised streams to disk, operator prompts, optional live view.

    Start: with guidance at a terminal the cameras open first (a missing one is an error before
    anything is written) and Enter starts the recording; otherwise it starts at once. Stop: Ctrl-C,
    SIGTERM, q + Enter, --duration, or "Assembly complete". With guidance and without --live, Enter
    moves the prompts on. Every way of stopping finalises the session; `asmcheck info SESSION`
    then shows its frame, drop and miss counts.
    """
    import signal

    from recorder.capture import Recorder
    from recorder.config import load_procedure
    from recorder.record_options import RecordOptions
    from recorder.rig import default_rig, load_rig
    from recorder.session import ensure_new_session_dir, open_session, session_summary
    from recorder.sim.station import SimOptions
    from recorder.sources.build import build_sources
    from recorder.terminal_keys import TerminalKeys

    ensure_new_session_dir(session)
    guided = not no_guidance and not calibration
    sim_set = [name for name, value in (("--scale", scale), ("--seed", seed), ("--operator", operator), ("--deviation", deviation)) if value is not None]
    if sim_set and source != "sim":
        raise AsmcheckError(None, f"{', '.join(sim_set)}: only for --source sim")
    if stage_models is not None and not live:
        raise AsmcheckError(stage_models, "--stage-models needs --live")
    if loop and not (source == "sim" or source.startswith("replay:")):
        raise AsmcheckError(None, "--loop: only for --source sim or replay:SESSION")
    proc = load_procedure(procedure)
    the_rig = default_rig() if rig is None else load_rig(rig)
    sim_options = SimOptions(seed=seed or 0, scale=0.25 if scale is None else scale, operator=operator or 0, deviation=deviation or "none", fps=fps)
    sources, rec_rig = build_sources(source, the_rig, fps=fps, sim_options=sim_options, procedure=proc, loop=loop)
    depth_streams = {f"{cam.name}_depth": depth_every for cam in rec_rig if cam.kind == "rgbd" and depth_every > 1}
    options = RecordOptions(
        duration_s=duration,
        min_free_mb=min_free_mb,
        queue_s=queue_s,
        station=station,
        mode="calibration" if calibration else "assembly",
        stop_when_complete=not calibration,
        every=depth_streams,
        colour_quality=mjpeg_quality,
        wait_for_start=guided and sys.stdin is not None and sys.stdin.isatty(),
    )
    observers: list = []
    viewer = None
    recorder_ref: list = []

    def on_event(record) -> None:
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

    if calibration:
        from recorder.calibration_capture import CalibrationCapture
        from recorder.sim.calibration import parse_pattern

        colour = {cam.name: cam.name for cam in rec_rig}
        observers.append(
            CalibrationCapture(
                session / "captures",
                colour,
                parse_pattern(pattern),
                board_views,
                on_capture=lambda i, views: recorder_ref[0].event("calibration_capture", index=i, views=list(views)),
            )
        )
    if live:
        from analysis.pipeline.live_analysis import LiveAnalysis

        observers.append(LiveAnalysis(rec_rig, proc, stage_models=stage_models, tap_fps=options.tap_fps, fps=fps))
    if rerun:
        from review.live_view import LiveView, start_viewer

        viewer = start_viewer(rerun_bind, rerun_port)
        if viewer.web_url:
            typer.echo(f"live view: open {viewer.web_url}")
        observers.append(LiveView(rec_rig, proc, url=viewer.url))
    recorder = Recorder(session, sources, rec_rig, proc, options, guide=guided, observers=observers, on_event=on_event)
    recorder_ref.append(recorder)
    signal.signal(signal.SIGTERM, lambda *_: recorder.stop("SIGTERM"))
    signal.signal(signal.SIGINT, lambda *_: recorder.stop("Ctrl-C"))
    if guided:
        if sys.stdin is not None and sys.stdin.isatty():
            typer.echo("Enter: next prompt   q + Enter: stop   Ctrl-C: stop" if not live else "q + Enter: stop   Ctrl-C: stop")
        TerminalKeys(recorder, sys.stdin).start()
    try:
        written = recorder.run()
    finally:
        if viewer is not None and viewer.process is not None and viewer.web_url:
            viewer.stop()  # a headless web server started for this session ends with it; a native window stays open
    if written is None:
        typer.echo("stopped before the start: nothing was recorded")
        return
    info_session = open_session(session)
    typer.echo("\n".join(session_summary(info_session)))
    if calibration:
        typer.echo(f"calibrate with: asmcheck calibrate {session / 'captures'}")
    if not info_session.complete:
        raise typer.Exit(1)


class _RichReporter:
    """Draws one progress bar per step at the terminal."""

    def __init__(self) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = Console(stderr=True)
        self.progress = Progress(
            TextColumn("{task.description:<12}"), BarColumn(), TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn(), console=self.console
        )
        self.tasks: dict[str, int] = {}

    def step_started(self, step, reason: str) -> None:
        self.progress.start()
        self.tasks[step.name] = self.progress.add_task(step.name, total=None)
        logging.getLogger("asmcheck").info("%s: running (%s)", step.name, reason)

    def step_progress(self, step, done: int, total: int) -> None:
        self.progress.update(self.tasks[step.name], completed=done, total=total)

    def step_finished(self, step, outcome) -> None:
        if step.name in self.tasks:
            task = self.progress.tasks[self.tasks[step.name]]
            self.progress.update(self.tasks[step.name], completed=task.total or 1, total=task.total or 1)
            self.progress.stop()
        if outcome.status == "skipped":
            typer.echo(f"{step.name}: skipped ({outcome.reason})" if outcome.reason != "up to date" else f"{step.name}: up to date, skipped")
        else:
            typer.echo(f"{step.name}: done in {outcome.seconds:.2f} s ({outcome.reason})")
            for line in outcome.lines:
                typer.echo(f"  {line}")


@app.command()
def analyze(
    session: Annotated[
        Path, typer.Argument(help="SESSION folder, or a folder of sessions (every subfolder with a session.json is analysed).", show_default=False)
    ],
    from_step: Annotated[str | None, typer.Option("--from", help="Rerun this step and every later one.", show_default=False)] = None,
    force: Annotated[bool, typer.Option("--force", help="Rerun every step, even if up to date.")] = False,
    jobs: Annotated[int, typer.Option("--jobs", "-j", min=1, help="Sessions analysed at once, each in its own process (a folder of sessions).")] = 1,
    procedure: ProcedureOpt = None,
    settings: SetOpt = None,
    hand_model: Annotated[
        Path | None, typer.Option(help="MediaPipe hand_landmarker.task (default: $ASMCHECK_HAND_MODEL or the user cache).", show_default=False)
    ] = None,
) -> None:
    """Analyse a SESSION: run each step whose outputs are missing or out of date, writing SESSION/analysis/.

    Steps, in order: sync (frame sets by nearest host timestamp), keypoints2d (MediaPipe in every view), depth (Kinect depth at the
    keypoints), keypoints3d (DLT + Levenberg-Marquardt fusion with depth), smooth (temporal filter), stages (YOLO group on the
    fixture crops; needs settings.stages.models), actions (actions between the stage transitions), score (each action's
    similarity to the registered template; needs settings.score.model), verdict (SESSION/analysis/report.json), review
    (everything as one Rerun recording, SESSION/analysis/review.rrd; open it with `asmcheck review SESSION`).

    Given a folder of sessions, analyses each (--jobs at a time, in parallel processes; each session's step log goes to
    SESSION/analysis/analyze.log), prints one line per session, and a failing session does not stop the others.

    Exit code: 0 when the verdict is PASS (or no verdict could be given: the reason is printed), 1 when it is FAIL,
    2 for bad input. For a folder: 2 if any session could not be analysed, else 1 if any verdict is FAIL, else 0.
    """
    from analysis.pipeline.runner import run_pipeline
    from analysis.verdict.verdict import read_report, report_lines
    from review.build import ANALYZE_STEPS

    if not (session / "session.json").is_file() and session.is_dir():
        _analyze_folder(session, jobs=jobs, force=force, from_step=from_step, procedure=procedure, settings=settings, hand_model=hand_model)
        return
    outcomes = run_pipeline(
        session,
        steps=ANALYZE_STEPS,
        from_step=from_step,
        force=force,
        procedure_path=procedure,
        overrides=settings or (),
        reporter=_RichReporter(),
        hand_model=hand_model,
    )
    verdict = next(o for o in outcomes if o.name == "verdict")
    if verdict.status == "skipped" and verdict.reason != "up to date":
        typer.echo(f"no verdict: {verdict.reason}")
        return
    report = read_report(session)
    typer.echo("\n".join(report_lines(report)))
    if report["verdict"] != "pass":
        raise typer.Exit(1)


def _analyze_folder(
    folder: Path, *, jobs: int, force: bool, from_step: str | None, procedure: Path | None, settings: list[str] | None, hand_model: Path | None
) -> None:
    """``analyze`` on a folder of sessions: one process per session, ``jobs`` at a time."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from analysis.pipeline.batch import analyze_sessions, find_sessions

    if from_step is not None:
        raise AsmcheckError(folder, "--from applies to one SESSION; for a folder of sessions use --force or change the settings")
    sessions = find_sessions(folder)
    typer.echo(f"analysing {len(sessions)} sessions in {folder}, {jobs} at a time")
    progress = Progress(TextColumn("{task.description:<12}"), BarColumn(), TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn())
    with progress:
        task = progress.add_task("sessions", total=len(sessions))

        def done(result) -> None:
            progress.advance(task)
            progress.console.print(_batch_line(result), highlight=False, markup=False)

        results = analyze_sessions(
            sessions,
            jobs=jobs,
            steps="review.build:ANALYZE_STEPS",
            procedure_path=procedure,
            overrides=settings or (),
            force=force,
            hand_model=hand_model,
            on_result=done,
        )
    counts = {k: sum(r.status == k for r in results) for k in ("pass", "fail", "no verdict", "error")}
    typer.echo(f"{len(results)} sessions: " + ", ".join(f"{n} {k}" for k, n in counts.items() if n))
    if counts["error"]:
        raise typer.Exit(2)
    if counts["fail"]:
        raise typer.Exit(1)


def _batch_line(result) -> str:
    """One session's outcome in a batch, with the verdict's reasons or the error."""
    head = f"{result.session.name}: {result.status.upper() if result.status in ('pass', 'fail') else result.status} ({result.seconds:.0f} s)"
    if result.status == "fail":
        return head + "".join(f"\n    - {r}" for r in result.reasons)
    if result.detail:
        return f"{head}: {result.detail}"
    return head


@app.command()
def review(
    session: SessionArg,
    serve: Annotated[bool, typer.Option("--serve", help="Serve the web viewer (not the native one) and print its URL; Ctrl-C stops it.")] = False,
    bind: Annotated[str, typer.Option(help="Address the web viewer and its data server listen on (loopback unless you ask).")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Data (gRPC) port for --serve; 0 picks a free one.")] = 0,
    web_port: Annotated[int, typer.Option(help="Web viewer (HTTP) port for --serve; 0 picks a free one.")] = 0,
    save: Annotated[Path | None, typer.Option(help="Only write the recording to this .rrd file (nothing is opened).", show_default=False)] = None,
    force: ForceOpt = False,
    procedure: ProcedureOpt = None,
    settings: SetOpt = None,
) -> None:
    """Open a SESSION's Rerun recording (SESSION/analysis/review.rrd, written first if missing or out of date).

    The native viewer needs a display; `--serve` serves the web viewer on 127.0.0.1 and prints the URL to open; `--save PATH`
    writes the recording elsewhere and opens nothing.
    """
    from analysis.pipeline.runner import load_session_procedure, run_pipeline
    from recorder.session import open_session
    from review import viewer
    from review.build import OUTPUT, STEP, write_review

    if save is not None:
        _refuse_overwrite(save, force)
        sess = open_session(session)
        tmp = save.with_name(f".{save.name}.incomplete")
        summary = write_review(sess, load_session_procedure(sess, procedure, settings or ()), tmp)
        tmp.replace(save)
        typer.echo(f"wrote {save}: {save.stat().st_size / 1e6:.1f} MB; logged: {', '.join(summary.logged)}")
        return
    run_pipeline(session, steps=(STEP,), procedure_path=procedure, overrides=settings or (), reporter=_RichReporter())
    rrd = Path(session) / "analysis" / OUTPUT
    if not serve:
        viewer.open_native(rrd)
        typer.echo(f"opened {rrd} in the Rerun viewer")
        return
    server = viewer.serve(rrd, bind=bind, grpc_port=port, web_port=web_port)
    typer.echo(f"serving {rrd} on {bind}\nopen {server.url}\n(Ctrl-C stops)")
    try:
        server.process.wait()
    finally:
        server.stop()


def _defaults_to(command: str) -> type[TyperGroup]:
    """A command group where ``GROUP ARGS...`` means ``GROUP <command> ARGS...`` unless ARGS names a subcommand."""

    class _Group(TyperGroup):
        def parse_args(self, ctx, args: list[str]) -> list[str]:
            if args and args[0] not in self.commands and args[0] not in ("--help", "-h"):
                args = [command, *args]
            return super().parse_args(ctx, args)

    return _Group


simulate_app = typer.Typer(
    cls=_defaults_to("session"),
    help="Simulate the station without hardware: `asmcheck simulate OUT` writes a SESSION (three rendered views, registered depth, "
    "ground truth); `asmcheck simulate calibration OUT` renders chessboard captures.",
    no_args_is_help=True,
)
app.add_typer(simulate_app, name="simulate")


def _progress_bar(label: str):
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn(), console=Console(stderr=True))


@simulate_app.command("session")
def simulate_session_cmd(
    out: Annotated[Path, typer.Argument(help="New SESSION folder to write (must not exist or be empty).", show_default=False)],
    seed: Annotated[int, typer.Option(help="Scene, timing and noise randomness.")] = 0,
    scale: Annotated[float, typer.Option(help="Image scale (intrinsics scaled with it); 0.25 renders 16x fewer pixels.")] = 1.0,
    operator: Annotated[int, typer.Option(help="Simulated operator: hand size, skin, speed and style.")] = 0,
    deviation: Annotated[str, typer.Option(help="none | skip-stage | swap-order | wrong-motion | incomplete | rework")] = "none",
    duration: Annotated[float | None, typer.Option(help="Session length in s (default: the operator's natural pace).", show_default=False)] = None,
    fps: Annotated[float, typer.Option(help="Frame rate of every stream.")] = 30.0,
    drop_rate: Annotated[float, typer.Option(help="Fraction of frames each camera drops.")] = 0.0,
    drift_ppm: Annotated[float, typer.Option(help="Kinect device-clock drift against the host, ppm.")] = 80.0,
    table: Annotated[str, typer.Option(help="Table top: esd (blue-grey ESD mat) | wood (the first simulator versions' top).")] = "esd",
    procedure: ProcedureOpt = None,
    rig: RigOpt = None,
) -> None:
    """Render a simulated assembly session in the real SESSION format, with ground truth in OUT/ground_truth/."""
    from recorder.config import load_procedure
    from recorder.rig import load_rig
    from recorder.sim.station import SimOptions, simulate_session

    options = SimOptions(
        seed=seed,
        scale=scale,
        operator=operator,
        deviation=deviation,
        duration_s=duration,
        fps=fps,
        drop_rate=drop_rate,
        kinect_drift_ppm=drift_ppm,
        table=table,
    )
    proc = load_procedure(procedure)
    the_rig = None if rig is None else load_rig(rig)
    with _progress_bar("simulate") as bar:
        task = bar.add_task("render", total=None)
        result = simulate_session(out, options, proc, the_rig, progress=lambda d, t: bar.update(task, completed=d, total=t))
    frames = ", ".join(f"{k} {v}" for k, v in result.frames.items())
    typer.echo(f"wrote {result.path}: {result.duration_s:.1f} s, {frames} frames; deviation {deviation}")
    for dev in result.truth["deviations"]:
        typer.echo(f"  deviation: {dev['detail']}")


@simulate_app.command("calibration")
def simulate_calibration_cmd(
    out: Annotated[Path, typer.Argument(help="New folder for the chessboard images (must not exist or be empty).", show_default=False)],
    pattern: Annotated[str, typer.Option(help="Inner corners of the board, COLSxROWS.")] = "9x6",
    square_mm: Annotated[float, typer.Option(help="Edge of one square, mm.")] = 25.0,
    captures: Annotated[int, typer.Option(help="Images per camera for intrinsics, and synchronised sets for extrinsics.")] = 15,
    seed: Annotated[int, typer.Option(help="Board poses, blur and noise.")] = 0,
    scale: Annotated[float, typer.Option(help="Image scale (intrinsics scaled with it).")] = 1.0,
    blurred: Annotated[float, typer.Option(help="Fraction of images given motion blur (for testing curation).")] = 0.1,
    rig: RigOpt = None,
) -> None:
    """Render chessboard captures for `asmcheck calibrate`.

    Writes OUT/<camera>/intr_*.png (per camera), OUT/<camera>/sync_NNN.png (synchronised) and OUT/true_rig.json.
    """
    from recorder.rig import load_rig
    from recorder.sim.calibration import parse_pattern, simulate_calibration

    the_rig = None if rig is None else load_rig(rig)
    cols_rows = parse_pattern(pattern)
    with _progress_bar("render") as bar:
        task = bar.add_task("render", total=None)
        result = simulate_calibration(
            out, cols_rows, square_mm, captures, seed, scale, blurred, the_rig, progress=lambda d, t: bar.update(task, completed=d, total=t)
        )
    n_blur = sum(r["blurred"] for r in result.truth["images"])
    typer.echo(f"wrote {len(result.truth['images'])} images to {result.path} ({n_blur} motion-blurred); true rig in {result.path / 'true_rig.json'}")


calibrate_app = typer.Typer(
    cls=_defaults_to("run"),
    help="Calibrate the rig from chessboard images (`asmcheck calibrate DIR ...`), or import / export other rig formats.",
    no_args_is_help=True,
)
app.add_typer(calibrate_app, name="calibrate")

UnitOpt = Annotated[
    float | None, typer.Option("--unit-m", help="Metres per translation unit in the other file (default: 0.001 for anipose, 1 otherwise).", show_default=False)
]
WorldOpt = Annotated[str | None, typer.Option("--world", help="Camera whose frame is the world frame (default: the first).", show_default=False)]


def _refuse_overwrite(path: Path, force: bool) -> None:
    if path.exists() and not force:
        raise AsmcheckError(path, "already exists; pass --force to replace it (nothing was overwritten)")


@calibrate_app.command("run")
def calibrate_run(
    folder: Annotated[
        Path,
        typer.Argument(
            help="DIR with one subfolder per camera (its name is the camera name); equal file names across subfolders are one synchronised capture.",
            show_default=False,
        ),
    ],
    pattern: Annotated[str, typer.Option(help="Inner corners of the board, COLSxROWS.")] = "9x6",
    square_mm: Annotated[float, typer.Option(help="Edge of one square, mm.")] = 25.0,
    out: Annotated[Path | None, typer.Option(help="Rig JSON to write (default: calib_data/<DIR name>.json in the package).", show_default=False)] = None,
    intrinsics_only: Annotated[bool, typer.Option(help="Calibrate each camera's intrinsics only (writes an intrinsics file, not a rig).")] = False,
    world: WorldOpt = None,
    model: Annotated[str, typer.Option(help="Distortion model: standard (k1 k2 p1 p2 k3) or rational (8 coefficients).")] = "standard",
    initial: Annotated[
        Path | None, typer.Option(help="Start intrinsics from this rig or intrinsics file (e.g. the Kinect's factory calibration).", show_default=False)
    ] = None,
    min_images: Annotated[int, typer.Option(help="Never drop a camera below this many images.")] = 8,
    blur_ratio: Annotated[float, typer.Option(help="Reject a board whose Laplacian variance is below this share of the camera's median.")] = 0.35,
    outlier_px: Annotated[float, typer.Option(help="Drop images whose reprojection RMS exceeds max(this, 3 x median).")] = 1.0,
    force: ForceOpt = False,
) -> None:
    """Calibrate intrinsics and extrinsics from chessboard images; print and write a quality report."""
    import json

    import calib_data
    from analysis.calibration.boards import CalibSettings
    from analysis.calibration.calibrate import calibrate_rig
    from analysis.calibration.intrinsics_file import intrinsics_to_dict, load_initial_intrinsics
    from analysis.calibration.report import report_lines
    from recorder.rig import save_rig
    from recorder.sim.calibration import parse_pattern

    settings = CalibSettings(parse_pattern(pattern), square_mm, model, min_images, blur_ratio, outlier_px, world, intrinsics_only=intrinsics_only)
    target = out if out is not None else Path(calib_data.__file__).with_name(f"{folder.name}{'_intrinsics' if intrinsics_only else ''}.json")
    report_path = target.with_name(f"{target.stem}.calibration_report.json")
    _refuse_overwrite(target, force)
    start = load_initial_intrinsics(initial) if initial is not None else None
    with _progress_bar("detect") as bar:
        task = bar.add_task("detect", total=None)
        result = calibrate_rig(folder, settings, start, progress=lambda d, t: bar.update(task, completed=d, total=t))
    for line in report_lines(result.report):
        typer.echo(line)
    target.parent.mkdir(parents=True, exist_ok=True)
    if result.rig is None:
        target.write_text(json.dumps(intrinsics_to_dict(result.cameras), indent=2) + "\n", encoding="utf-8")
    else:
        summary = {k: result.report[k] for k in ("pattern", "square_mm", "model", "extrinsics", "board", "warnings")}
        summary["rms_px"] = {c: v["rms_px"] for c, v in result.report["cameras"].items()}
        from dataclasses import replace

        save_rig(replace(result.rig, metadata={"calibration_report": summary}), target)
    report_path.write_text(json.dumps(result.report, indent=2) + "\n", encoding="utf-8")
    typer.echo(f"wrote {target} and {report_path}")


@calibrate_app.command("import")
def calibrate_import(
    source: Annotated[Path, typer.Argument(help="The other file (or, for dat, the folder of .dat files).", show_default=False)],
    fmt: Annotated[str, typer.Option("--format", help="anipose (aniposelib TOML) | opencv (YAML) | dat (the reference rig's text files)")],
    out: Annotated[Path, typer.Option(help="Rig JSON to write.")],
    unit_m: UnitOpt = None,
    size: Annotated[
        str | None, typer.Option(help="Image size WxH where the format does not store it (dat, OpenCV's stereo layout).", show_default=False)
    ] = None,
    world: WorldOpt = None,
    force: ForceOpt = False,
) -> None:
    """Import a rig from another calibration format into asmcheck's rig JSON."""
    from recorder.rig import save_rig
    from recorder.rig_formats import parse_size, rig_from_anipose, rig_from_dat, rig_from_opencv_yaml

    _refuse_overwrite(out, force)
    wh = parse_size(size) if size else None
    if fmt == "anipose":
        rig = rig_from_anipose(source, 0.001 if unit_m is None else unit_m, world)
    elif fmt == "opencv":
        rig = rig_from_opencv_yaml(source, 1.0 if unit_m is None else unit_m, world, size=wh)
    elif fmt == "dat":
        if wh is None:
            raise AsmcheckError(source, "the .dat format stores no image size: give --size WxH")
        if unit_m is None:
            raise AsmcheckError(source, "the .dat translations are in the calibration board's units: give --unit-m (metres per unit)")
        rig = rig_from_dat(source, wh, unit_m, world)
    else:
        raise AsmcheckError(None, f"--format {fmt!r}: expected anipose, opencv or dat")
    save_rig(rig, out)
    typer.echo(f"wrote {out}: {', '.join(rig.names)} (world = {rig.world_camera})")


@calibrate_app.command("export")
def calibrate_export(
    rig_path: Annotated[Path, typer.Argument(help="asmcheck rig JSON.", show_default=False)],
    fmt: Annotated[str, typer.Option("--format", help="anipose (aniposelib TOML) | opencv (YAML)")],
    out: Annotated[Path, typer.Option(help="File to write.")],
    unit_m: UnitOpt = None,
    force: ForceOpt = False,
) -> None:
    """Export an asmcheck rig to another calibration format."""
    from recorder.rig import load_rig
    from recorder.rig_formats import rig_to_anipose, write_opencv_yaml

    _refuse_overwrite(out, force)
    rig = load_rig(rig_path)
    if fmt == "anipose":
        out.write_text(rig_to_anipose(rig, 0.001 if unit_m is None else unit_m), encoding="utf-8")
    elif fmt == "opencv":
        write_opencv_yaml(rig, out, 1.0 if unit_m is None else unit_m)
    else:
        raise AsmcheckError(None, f"--format {fmt!r}: expected anipose or opencv")
    typer.echo(f"wrote {out}")


template_app = typer.Typer(help="Standard templates: correct sessions whose actions the others are compared with.", no_args_is_help=True)
app.add_typer(template_app, name="template")


@template_app.command("add")
def template_add(
    session: SessionArg,
    templates: Annotated[Path | None, typer.Option(help="Templates folder (default: the procedure's templates.dir).", show_default=False)] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace the procedure's existing template.")] = False,
    procedure: ProcedureOpt = None,
    settings: SetOpt = None,
) -> None:
    """Register an analysed, correct SESSION's actions as the standard template of its procedure."""
    from analysis.pipeline.runner import load_session_procedure
    from analysis.verdict.templates import add_template
    from recorder.session import open_session

    proc = load_session_procedure(open_session(session), procedure, settings or ())
    t = add_template(session, proc, templates, force)
    typer.echo(f"template for {proc.name!r}: {len(t.actions)} actions from {t.session}; wrote {t.folder}")


train_app = typer.Typer(help="Train the models of a new product from its sessions.", no_args_is_help=True)
app.add_typer(train_app, name="train")


@train_app.command("stages")
def train_stages(
    sessions: Annotated[
        list[Path], typer.Option("--sessions", help="Sessions with stage labels (simulator truth): --sessions S [S ...]; the last --val of them validate.")
    ],
    out: Annotated[Path, typer.Option(help="New folder for the models and manifest.json.")],
    more: Annotated[list[Path] | None, typer.Argument(help="More sessions (what follows --sessions S).", show_default=False)] = None,
    mode: Annotated[str, typer.Option(help="group (one model per stage over k-1, k, k+1: the thesis's YOLO group) or single.")] = "group",
    epochs: Annotated[
        int | None,
        typer.Option(
            help="Training epochs per model (with --from-single: of the single model the cells start from). Default: 10 for single, "
            "8 for group (its cells see 1.4 times the images; 8 keep it within 20 minutes on 2 cores).",
            show_default=False,
        ),
    ] = None,
    imgsz: Annotated[int, typer.Option(help="Square input size of the fixture crops, px.")] = 128,
    stride: Annotated[int, typer.Option(help="Use every n-th frame of each view (see --sampling for stages shorter than the others).")] = 3,
    sampling: Annotated[
        str,
        typer.Option(
            help="even (default): every --stride-th frame of every stage; dense: a stage shorter than the median stage proportionally more "
            "often (the last stage, a third as long, at every frame), so it gives about as many distinct images (better for single, "
            "not for group: README).",
        ),
    ] = "even",
    val: Annotated[int, typer.Option("--val", help="How many of the sessions (the last ones) validate.")] = 1,
    weights: Annotated[
        Path | None, typer.Option(help="Start from these ultralytics weights instead of the untrained packaged yaml.", show_default=False)
    ] = None,
    task: Annotated[
        str, typer.Option(help="classify (yolov8n-cls on fixture crops, the default, cheapest) or detect (yolov8s on whole frames, the thesis's choice).")
    ] = "classify",
    device: Annotated[str, typer.Option(help="Training device: cpu, or cuda / cuda:0 where there is one.")] = "cpu",
    from_single: Annotated[
        bool, typer.Option("--from-single", help="Group: first train a single model for --epochs, then start every cell from it for --cell-epochs.")
    ] = False,
    cell_epochs: Annotated[int, typer.Option(help="With --from-single or --base-model: epochs of each cell.")] = 3,
    base_model: Annotated[
        Path | None,
        typer.Option(help="Group: start every cell from this trained single model (a folder from --mode single) instead of training one.", show_default=False),
    ] = None,
    seed: Annotated[int, typer.Option(help="ultralytics' training seed (weight initialisation and batch order); training is deterministic for one seed.")] = 0,
    cell_images: Annotated[
        str | None,
        typer.Option(
            help="Group: what each cell learns from. all (default): also the other stages' images, as 'before' or 'after' the cell "
            "(subsampled to half of its end stage's count); neighbours: only its stages' images (the thesis).",
            show_default=False,
        ),
    ] = None,
    procedure: ProcedureOpt = None,
) -> None:
    """Train the stage models (offline, from ultralytics' packaged yaml); writes OUT/model_<id>.pt and OUT/manifest.json.

    Labels come from each session's stage_labels.csv (start_s,end_s,stage; seconds from the first frame) where an engineer wrote
    one, else from the simulator's truth. Sessions are split, never frames: the last --val sessions validate.
    """
    from analysis.stages.training import train_stage_models
    from recorder.config import load_procedure

    with _progress_bar("train") as bar:
        bar_task = bar.add_task("train", total=None)
        manifest = train_stage_models(
            [*sessions, *(more or [])],
            out,
            load_procedure(procedure),
            mode,
            val,
            epochs,
            imgsz,
            stride,
            weights=weights,
            progress=lambda d, t: bar.update(bar_task, completed=d, total=t),
            task=task,
            device=device,
            group_init=from_single,
            cell_epochs=cell_epochs,
            base_model=base_model,
            seed=seed,
            cell_images=cell_images,
            sampling=sampling,
        )
    for cell, info in manifest["cells"].items():
        metric = f"val top-1 {info['val_top1']:.3f}" if "val_top1" in info else f"val mAP50 {info['val_map50']:.3f}"
        typer.echo(f"  model {cell}: stages {info['stages']}, {metric}, {info['seconds_per_epoch']:.1f} s/epoch")
    typer.echo(f"wrote {out}")


eval_app = typer.Typer(help="Evaluate trained models on held-out sessions.", no_args_is_help=True)
app.add_typer(eval_app, name="eval")


@eval_app.command("stages")
def eval_stages(
    models: Annotated[list[Path], typer.Option("--models", help="Folder(s) written by `asmcheck train stages` (several: compared side by side).")],
    sessions: Annotated[list[Path], typer.Option("--sessions", help="Held-out simulated sessions (not used for training): --sessions S [S ...].")],
    more: Annotated[list[Path] | None, typer.Argument(help="More sessions (what follows --sessions S).", show_default=False)] = None,
    procedure: ProcedureOpt = None,
    settings: SetOpt = None,
) -> None:
    """Per-stage precision and recall, confusion, timeline accuracy and transition delays on held-out sessions.

    Given group and single models together (several of each: trained with different seeds), it ends
    with the two modes set against each other: each model's macro recall and adjacent-stage
    confusion, how many (group, single) pairs the group wins, and a 95% interval of the difference
    of the modes' means that draws sessions and models again.
    """
    from analysis.stages.evaluation import compare_modes, comparison_lines, eval_lines, evaluate_session, summarise, view_confusions
    from analysis.stages.models import StageModels
    from recorder.config import load_procedure

    proc = load_procedure(procedure, settings or ())
    held_out = [*sessions, *(more or [])]
    confusions: dict[str, list] = {"group": [], "single": []}  # per model: (sessions, n, n) arrays
    for folder in models:
        sm = StageModels(folder)
        results = []
        with _progress_bar(f"eval {folder.name}") as bar:
            task = bar.add_task("eval", total=len(held_out))
            for s in held_out:
                results.append(evaluate_session(sm, s, proc, proc.settings.stages))
                bar.advance(task)
        for line in eval_lines(f"{folder} ({sm.mode})", summarise(results, len(proc.stages))):
            typer.echo(line)
        confusions[sm.mode].append(view_confusions(results, len(proc.stages)))
    if confusions["group"] and confusions["single"]:
        for line in comparison_lines(compare_modes(confusions["group"], confusions["single"])):
            typer.echo(line)


DataOpt = Annotated[list[str], typer.Option("--data", help="Motion data: fpha:DIR (FPHA's Hand_pose_annotation_v1, or a folder holding it); repeatable.")]
SeedOpt = Annotated[int, typer.Option(help="Seed of the pair draws and of training.")]


def _load_motions(specs: list[str]):
    from analysis.verdict.motion_sources import load_data

    return [m for spec in specs for m in load_data(spec)]


def _similarity_config(name: str, epochs: int | None):
    from analysis.similarity.evaluation import with_epochs
    from analysis.similarity.model import THESIS_CONFIG, ModelConfig

    if name not in ("default", "thesis"):
        raise AsmcheckError(None, f"--config {name!r}: expected default or thesis")
    return with_epochs(ModelConfig() if name == "default" else THESIS_CONFIG, epochs)


ConfigOpt = Annotated[
    str, typer.Option("--config", help="default (asmcheck's, chosen by measurement) or thesis (d_model 128, 8 heads, 100 frames, no augmentation).")
]
EpochsOpt = Annotated[int | None, typer.Option(help="Training epochs (default: the configuration's).", show_default=False)]


@train_app.command("similarity")
def train_similarity(
    data: DataOpt,
    out: Annotated[Path, typer.Option(help="New folder for model.safetensors and model.json.")],
    config: Annotated[
        str | None,
        typer.Option(
            "--config", help="default (asmcheck's, chosen by measurement) or thesis (d_model 128, 8 heads, 100 frames, no augmentation).", show_default=False
        ),
    ] = None,
    epochs: EpochsOpt = None,
    seed: SeedOpt = 0,
    device: Annotated[str, typer.Option(help="cpu, or cuda where there is one.")] = "cpu",
    init: Annotated[
        Path | None,
        typer.Option(
            help="Fine-tune: start from this trained model (its architecture and normalisation), e.g. an FPHA model on sessions:DIR.", show_default=False
        ),
    ] = None,
) -> None:
    """Train the Siamese Transformer on same/different-action pairs; 15% of the sequences (per action) validate and set the threshold.

    Data: fpha:DIR (FPHA's Hand_pose_annotation_v1), or sessions:DIR (analysed sessions; actions the simulator's truth marks as
    done with the wrong motion are their own class). Fine-tuning an FPHA model on session data: --init MODEL_DIR.
    """
    from analysis.similarity.evaluation import train_and_save

    if out.exists() and any(out.iterdir()):
        raise AsmcheckError(out, "already exists and is not empty (nothing was overwritten)")
    motions = _load_motions(data)
    start = None
    if init is not None:
        if config is not None:
            raise AsmcheckError(init, "--init takes the configuration of that model: leave out --config")
        from analysis.similarity.evaluation import with_epochs
        from analysis.similarity.model import load_model

        base = load_model(init)
        cfg = with_epochs(base.config, epochs)
        start = base.network.state_dict()
    else:
        cfg = _similarity_config(config or "default", epochs)
    with _progress_bar("train") as bar:
        task = bar.add_task("train similarity", total=cfg.epochs)
        result = train_and_save(
            motions,
            out,
            cfg,
            data,
            seed,
            device,
            init=start,
            init_source=None if init is None else str(init),
            progress=lambda e, n, h: bar.update(task, completed=e, description=f"val acc {h['val_accuracy']:.3f}"),
        )
    typer.echo(f"validation: accuracy {result.val['accuracy']:.3f}, ROC-AUC {result.val['auc']:.3f} at threshold {result.threshold:.3f}")
    typer.echo(f"trained in {result.seconds:.0f} s ({result.step_ms:.0f} ms per step of {cfg.batch} pairs); wrote {out}")


@eval_app.command("score")
def eval_score(
    sessions: Annotated[
        list[Path],
        typer.Option("--sessions", help="Analysed simulated sessions, correct and wrong-motion ones (their truth labels the actions): --sessions S [S ...]."),
    ],
    more: Annotated[list[Path] | None, typer.Argument(help="More sessions (what follows --sessions S).", show_default=False)] = None,
    model: Annotated[Path | None, typer.Option(help="Similarity model (default: settings.score.model).", show_default=False)] = None,
    procedure: ProcedureOpt = None,
    settings: SetOpt = None,
) -> None:
    """Calibrate settings.score.threshold: score every action against the template; print the threshold that best
    separates correct from wrong-motion actions."""
    from analysis.similarity.model import load_model
    from analysis.verdict.score import calibrate_threshold
    from analysis.verdict.templates import load_template, template_dir
    from recorder.config import load_procedure

    proc = load_procedure(procedure, settings or ())
    template = load_template(proc)
    if template is None:
        raise AsmcheckError(template_dir(proc), f"no template registered for {proc.name!r} (asmcheck template add SESSION)")
    folder = model or (Path(proc.settings.score.model) if proc.settings.score.model else None)
    if folder is None:
        raise AsmcheckError(None, "give --model DIR or set settings.score.model")
    result = calibrate_threshold([*sessions, *(more or [])], proc, template, load_model(folder))
    typer.echo("| session | action | similarity | truth |")
    typer.echo("|---|---|---|---|")
    for r in result["rows"]:
        sim = "-" if r["similarity"] is None else f"{r['similarity']:.3f}"
        typer.echo(f"| {r['session']} | {r['action']} {r['name']} | {sim} | {'correct' if r['correct'] else 'wrong motion'} |")
    m = result["metrics"]
    n = sum(r["similarity"] is not None for r in result["rows"])
    typer.echo(f"threshold: {result['threshold']:.3f}  (accuracy {m['accuracy']:.3f}, ROC-AUC {m['auc']:.3f} over {n} scored actions)")


@eval_app.command("similarity")
def eval_similarity(
    data: DataOpt,
    model: Annotated[
        Path | None, typer.Option(help="A folder written by `asmcheck train similarity` (evaluated on --data at its own threshold).", show_default=False)
    ] = None,
    protocol: Annotated[
        str | None, typer.Option(help="Without --model: a (the thesis's random pairs, 80/20 after pairing) or b (subject-disjoint).", show_default=False)
    ] = None,
    test_subjects: Annotated[str, typer.Option(help="Protocol b: comma-separated test subjects.")] = "Subject_4",
    frames: Annotated[str | None, typer.Option(help="Protocol a: only sequences of MIN-MAX frames (the thesis: 70-130).", show_default=False)] = None,
    pairs: Annotated[int, typer.Option(help="Balanced test pairs (protocol b and --model).")] = 1000,
    seed: SeedOpt = 0,
    config: ConfigOpt = "default",
    epochs: EpochsOpt = None,
) -> None:
    """Pair accuracy, ROC-AUC and F1 (threshold from validation data only), with a DTW baseline on the same pairs; first line `accuracy: 0.xxx`."""
    from analysis.similarity.evaluation import evaluate_saved, protocol_a, protocol_b, table_lines
    from analysis.similarity.model import THESIS_CONFIG, load_model

    motions = _load_motions(data)
    if model is not None:
        m = load_model(model)
        result = evaluate_saved(m, motions, pairs, seed, m.meta.get("dtw_threshold"))
    elif protocol == "b":
        subjects = [s.strip() for s in test_subjects.split(",") if s.strip()]
        missing = set(subjects) - {mo.subject for mo in motions}
        if missing:
            raise AsmcheckError(None, f"--test-subjects: {', '.join(sorted(missing))} not in the data")
        thesis = THESIS_CONFIG if epochs is None else _similarity_config("thesis", epochs)
        with _progress_bar("train") as bar:
            tasks: dict[str, object] = {}

            def show(name: str, done: int, total: int) -> None:
                if name not in tasks:
                    tasks[name] = bar.add_task(f"train {name}", total=total)
                bar.update(tasks[name], completed=done)

            result = protocol_b(motions, subjects, pairs, seed, _similarity_config(config, epochs), thesis, progress=show)
    elif protocol == "a":
        rng = None
        if frames is not None:
            try:
                lo, hi = (int(v) for v in frames.split("-"))
                rng = (lo, hi)
            except ValueError:
                raise AsmcheckError(None, f"--frames {frames!r}: expected MIN-MAX, e.g. 70-130") from None
        with _progress_bar("train") as bar:
            task = bar.add_task("train", total=None)
            result = protocol_a(
                motions, seed, _similarity_config(config, epochs), rng, progress=lambda name, e, n: bar.update(task, completed=e, total=n),
                label="thesis config" if config == "thesis" else "asmcheck default",
            )  # fmt: skip
    else:
        raise AsmcheckError(None, "give --model DIR, or --protocol a or b")
    for line in table_lines(result):
        typer.echo(line)


bench_app = typer.Typer(help="Benchmarks: speed and accuracy, each against the obvious alternative, in one run.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


@bench_app.command("fusion")
def bench_fusion(
    session: Annotated[Path | None, typer.Option(help="A simulated SESSION to measure on (default: simulate one, about a minute).", show_default=False)] = None,
    noise_px: Annotated[float, typer.Option(help="Gaussian noise added to the true 2D joints, px.")] = 2.0,
    missing: Annotated[float, typer.Option(help="Share of 2D detections dropped.")] = 0.05,
    seed: Annotated[int, typer.Option(help="Noise seed.")] = 0,
    mediapipe: Annotated[bool, typer.Option(help="Also time MediaPipe per frame per view.")] = True,
) -> None:
    """3D fusion: error per solver variant on simulator truth, and batched vs per-point solver speed."""
    from analysis.hands.fusion_bench import fusion_benchmark, fusion_lines

    for line in fusion_lines(fusion_benchmark(session, noise_px, missing, seed, mediapipe)):
        typer.echo(line)


def _bench_session(session: Path | None, duration: float, tmp: Path) -> Path:
    """The benchmark's session: the one given, else ``duration`` seconds simulated at full size into ``tmp``."""
    if session is not None:
        return session
    from recorder.sim.station import SimOptions, simulate_session

    typer.echo(f"simulating {duration:.0f} s at full size ...")
    return simulate_session(tmp / "session", SimOptions(seed=0, duration_s=duration)).path


@bench_app.command("pipeline")
def bench_pipeline(
    session: Annotated[
        Path | None,
        typer.Option(help="SESSION to analyse (it is not modified). Default: simulate 60 s at full size first (about 10 minutes here).", show_default=False),
    ] = None,
    duration: Annotated[float, typer.Option(help="Seconds to simulate when no --session is given.")] = 60.0,
    workdir: Annotated[Path | None, typer.Option(help="Scratch folder (default: the system temp folder).", show_default=False)] = None,
    procedure: ProcedureOpt = None,
    settings: SetOpt = None,
) -> None:
    """Every analyze step from scratch: seconds, frame sets per second and the real-time factor per step and in total, and the
    peak memory of the process tree; the defaults (views in parallel) against the views one after another, and, when
    settings.stages.models is set, against the stage models on every frame set instead of settings.stages.every. Set the
    models with --set (settings.stages.models, settings.score.model, templates.dir) to time the whole pipeline."""
    import tempfile

    from analysis.pipeline.pipeline_bench import PipelineVariant, pipeline_benchmark, pipeline_lines
    from analysis.pipeline.runner import load_session_procedure
    from recorder.session import open_session
    from review.build import ANALYZE_STEPS

    overrides = tuple(settings or ())
    with tempfile.TemporaryDirectory(prefix="asmcheck-bench-", dir=workdir) as tmp:
        session = _bench_session(session, duration, Path(tmp))
        proc = load_session_procedure(open_session(session), procedure, overrides)
        variants = [PipelineVariant("defaults", overrides), PipelineVariant("views one after another", overrides, workers=1)]
        if proc.settings.stages.models and proc.settings.stages.every != 1:
            variants.append(PipelineVariant("stage models every frame set", (*overrides, "settings.stages.every=1")))
        result = pipeline_benchmark(session, list(ANALYZE_STEPS), variants, procedure_path=procedure, workdir=Path(tmp), progress=typer.echo)
        for line in pipeline_lines(result):
            typer.echo(line)


@bench_app.command("stages")
def bench_stages(
    models: Annotated[list[Path], typer.Option("--models", help="Folders written by `asmcheck train stages` (e.g. a single and a group), timed in one run.")],
    session: Annotated[Path, typer.Option(help="A SESSION to run them on.")],
    every: Annotated[int, typer.Option(help="Run the models on every n-th frame set.")] = 1,
) -> None:
    """Stage inference: frame sets per second of each model folder on one session (decode and crop, then models + state machine)."""
    from analysis.stages.stages_bench import stages_benchmark, stages_lines

    for line in stages_lines(stages_benchmark(models, session, every)):
        typer.echo(line)


@bench_app.command("similarity")
def bench_similarity(
    model: Annotated[Path, typer.Option(help="A folder written by `asmcheck train similarity`.")],
    data: DataOpt,
    pairs: Annotated[int, typer.Option(help="Pairs to score.")] = 2000,
    seed: SeedOpt = 0,
) -> None:
    """Similarity: pairs scored per second (model vs DTW, same pairs) and the training step time of both configurations."""
    from analysis.similarity.similarity_bench import similarity_benchmark, similarity_lines

    for line in similarity_lines(similarity_benchmark(model, _load_motions(data), pairs, seed)):
        typer.echo(line)


@bench_app.command("record")
def bench_record(
    duration: Annotated[float, typer.Option(help="Seconds recorded per variant.")] = 60.0,
    workdir: Annotated[Path | None, typer.Option(help="Where to record (default: the system temp folder); the disk under test.", show_default=False)] = None,
) -> None:
    """Recording at full size (1920x1080 colour + depth, 2 x 1024x576, 30 fps): drops, queue high-water and CPU per variant."""
    from recorder.record_bench import record_benchmark, record_lines

    for line in record_lines(record_benchmark(duration, progress=typer.echo, workdir=workdir)):
        typer.echo(line)


@bench_app.command("review")
def bench_review(
    session: Annotated[
        Path | None,
        typer.Option(help="SESSION to log (analysed or not). Default: simulate 60 s at full size first (about 10 minutes here).", show_default=False),
    ] = None,
    duration: Annotated[float, typer.Option(help="Seconds to simulate when no --session is given.")] = 60.0,
) -> None:
    """Review recording: .rrd size per minute and logging time, H.264 video against JPEG frames, in one run."""
    import tempfile

    from review.review_bench import review_benchmark, review_lines

    with tempfile.TemporaryDirectory(prefix="asmcheck-bench-") as tmp:
        session = _bench_session(session, duration, Path(tmp))
        for line in review_lines(review_benchmark(session)):
            typer.echo(line)


@app.command("import")
def import_cmd(
    session: Annotated[Path, typer.Argument(help="New SESSION folder to write.", show_default=False)],
    video: Annotated[list[Path], typer.Option("--video", help="A synchronised video, one per camera, in the calibration's camera order (repeatable).")],
    calibration: Annotated[Path, typer.Option(help="Rig JSON, or a folder of the reference rig's .dat files.")],
    depth: Annotated[Path | None, typer.Option(help="16-bit depth video registered to the first camera.", show_default=False)] = None,
    unit_m: Annotated[float, typer.Option("--unit-m", help="Metres per translation unit of a .dat calibration.")] = 1.0,
    procedure: ProcedureOpt = None,
) -> None:
    """Build a SESSION from existing synchronised videos plus a calibration, so they can be analysed."""
    from recorder.config import load_procedure
    from recorder.importer import import_videos

    with _progress_bar("import") as bar:
        task = bar.add_task("import", total=None)
        out = import_videos(session, video, calibration, depth, unit_m, load_procedure(procedure), progress=lambda d, t: bar.update(task, completed=d, total=t))
    typer.echo(f"wrote {out}")


@app.command("export")
def export_cmd(
    session: SessionArg,
    csv: Annotated[Path, typer.Option("--csv", help="CSV file to write: one row per frame set, <joint>_x_m ... columns (smoothed 3D keypoints).")],
    force: ForceOpt = False,
) -> None:
    """Export a session's 3D hand keypoints."""
    from analysis.hands.keypoints3d import export_csv

    _refuse_overwrite(csv, force)
    typer.echo(f"wrote {export_csv(session, csv)}")


def main() -> None:
    """Console-script entry point: runs the app and turns AsmcheckError into exit code 2."""
    try:
        app()
    except AsmcheckError as exc:
        if _state["debug"]:
            raise
        typer.echo(f"asmcheck: error: {exc.message}", err=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        typer.echo("asmcheck: interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
