"""``asmcheck simulate``: the station without hardware, a session or chessboard captures in the real formats."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from asmcheck.commands.options import Deviation, NewSessionArg, PatternOpt, ProcedureOpt, RigOpt, SquareOpt, defaults_to
from asmcheck.commands.progress import progress_bar

app = typer.Typer(
    cls=defaults_to("session"),
    help="Simulate the station without hardware: `asmcheck simulate OUT` writes a SESSION (three rendered views, the Kinect depth, "
    "ground truth); `asmcheck simulate suite OUT` a verdict suite of sessions of every deviation; `asmcheck simulate calibration OUT` "
    "renders chessboard captures.",
    no_args_is_help=True,
)


@app.command("session")
def render_session(
    out: NewSessionArg,
    seed: Annotated[int, typer.Option(help="Scene, timing and noise randomness (another seed: another session of the same operator).")] = 0,
    scale: Annotated[float, typer.Option(help="Image scale (intrinsics scaled with it); 0.25 renders 16x fewer pixels, for quick tests.")] = 1.0,
    operator: Annotated[int, typer.Option(help="Simulated operator: hand size, skin, speed and style.")] = 0,
    deviation: Annotated[
        Deviation, typer.Option(help="The operator's deviation from the procedure (none: a correct assembly; any other should be judged FAIL).")
    ] = Deviation.none,
    duration: Annotated[float | None, typer.Option(help="Session length in s (default: the operator's natural pace).", show_default=False)] = None,
    fps: Annotated[float, typer.Option(help="Frame rate of every stream.")] = 30.0,
    drop_rate: Annotated[float, typer.Option(help="Fraction of frames each camera drops (to test synchronisation).")] = 0.0,
    drift_ppm: Annotated[float, typer.Option(help="Kinect device-clock drift against the host, ppm.")] = 80.0,
    registered_depth: Annotated[
        bool,
        typer.Option(
            "--registered-depth",
            help="Render the Kinect depth registered to its colour image and write a schema-1 session (the design before depth had its own camera).",
        ),
    ] = False,
    procedure: ProcedureOpt = None,
    rig: RigOpt = None,
) -> None:
    """Render a simulated assembly session in the real SESSION format, with ground truth in OUT/ground_truth/.

    The table top is a blue-grey ESD mat; the views, depth and timestamps are what `asmcheck record` writes.
    """
    from recorder.config import load_procedure
    from recorder.rig import load_rig
    from recorder.sim.station import SimOptions, simulate_session

    options = SimOptions(
        seed=seed,
        scale=scale,
        operator=operator,
        deviation=deviation.value,
        duration_s=duration,
        fps=fps,
        drop_rate=drop_rate,
        kinect_drift_ppm=drift_ppm,
        registered_depth=registered_depth,
    )
    proc = load_procedure(procedure)
    the_rig = None if rig is None else load_rig(rig)
    with progress_bar("simulate") as bar:
        task = bar.add_task("render", total=None)
        result = simulate_session(out, options, proc, the_rig, progress=lambda d, t: bar.update(task, completed=d, total=t))
    frames = ", ".join(f"{k} {v}" for k, v in result.frames.items())
    typer.echo(f"wrote {result.path}: {result.duration_s:.1f} s, {frames} frames; deviation {deviation.value}")
    for dev in result.truth["deviations"]:
        typer.echo(f"  deviation: {dev['detail']}")


@app.command("suite")
def render_suite(
    out: Annotated[
        Path, typer.Argument(help="Folder for the suite's sessions and suite.json (an existing suite of the same options resumes).", show_default=False)
    ],
    per_mode: Annotated[int, typer.Option("--per-mode", min=1, help="Sessions of each deviation mode.")],
    seed: Annotated[int, typer.Option(help="Draws every session's seed, operator and the action its deviation hits.")] = 0,
    operators: Annotated[
        str, typer.Option(help="Operators drawn from, e.g. 1000-1999 or 5,7,9 (the shipped models learnt from 0-11, the demo uses 30-38).")
    ] = "1000-1999",
    scale: Annotated[float, typer.Option(help="Image scale of every session.")] = 0.5,
    fps: Annotated[float, typer.Option(help="Frame rate of every stream.")] = 10.0,
    modes: Annotated[str, typer.Option(help="Comma-separated deviation modes to render (e.g. none: correct sessions for templates).")] = ",".join(
        d.value for d in Deviation
    ),
    jobs: Annotated[int, typer.Option("--jobs", "-j", min=1, help="Sessions rendered at once (one process each).")] = 2,
    procedure: ProcedureOpt = None,
) -> None:
    """Render a verdict suite: PER_MODE sessions of every deviation mode, drawn from --seed, in parallel processes.

    Each session is `OUT/<mode>-<NNN>`; OUT/suite.json holds the plan (seed, operator, the action its deviation hits).
    Run it again to resume. Then `asmcheck analyze OUT --jobs N` and `asmcheck eval verdicts --sessions OUT`.
    The defaults (half scale, 10 frames per second) are the demo's.
    """
    from analysis.pipeline.workers import worker_pool
    from recorder.config import load_procedure
    from recorder.sim.station import SimOptions
    from recorder.sim.suite import parse_modes, parse_operators, plan_suite, render_suite, write_manifest

    SimOptions(scale=scale, fps=fps)  # checks the options before planning
    proc = load_procedure(procedure)
    plan = plan_suite(per_mode, seed, parse_operators(operators), proc, modes=parse_modes(modes))
    options = {"per_mode": per_mode, "seed": seed, "operators": operators, "modes": modes, "scale": scale, "fps": fps}
    if procedure is not None:
        options["procedure"] = str(procedure.resolve())
    write_manifest(out, plan, options)
    with worker_pool(jobs) as pool:
        paths = render_suite(out, plan, scale, fps, pool, say=typer.echo, procedure=proc)
    typer.echo(f"wrote {len(paths)} sessions to {out} ({per_mode} per deviation mode); plan in {out / 'suite.json'}")


@app.command("calibration")
def render_calibration(
    out: Annotated[Path, typer.Argument(help="New folder for the chessboard images (must not exist or be empty).", show_default=False)],
    pattern: PatternOpt = "9x6",
    square_mm: SquareOpt = 25.0,
    captures: Annotated[int, typer.Option(help="Images per camera for intrinsics, and synchronised sets for extrinsics.")] = 15,
    seed: Annotated[int, typer.Option(help="Board poses, blur and noise.")] = 0,
    scale: Annotated[float, typer.Option(help="Image scale (intrinsics scaled with it).")] = 1.0,
    blurred: Annotated[float, typer.Option(help="Fraction of images given motion blur (to test that calibration drops them).")] = 0.1,
    rig: RigOpt = None,
) -> None:
    """Render chessboard captures for `asmcheck calibrate`, with the rig they were rendered with as the truth.

    Writes `OUT/<camera>/intr_*.png` (per camera), `OUT/<camera>/sync_NNN.png` (synchronised) and OUT/true_rig.json.
    """
    from recorder.rig import load_rig
    from recorder.sim.calibration import parse_pattern, simulate_calibration

    the_rig = None if rig is None else load_rig(rig)
    cols_rows = parse_pattern(pattern)
    with progress_bar("render") as bar:
        task = bar.add_task("render", total=None)
        result = simulate_calibration(
            out, cols_rows, square_mm, captures, seed, scale, blurred, the_rig, progress=lambda d, t: bar.update(task, completed=d, total=t)
        )
    n_blur = sum(r["blurred"] for r in result.truth["images"])
    typer.echo(f"wrote {len(result.truth['images'])} images to {result.path} ({n_blur} motion-blurred); true rig in {result.path / 'true_rig.json'}")
