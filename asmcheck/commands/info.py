"""``asmcheck info``: the installation, or one SESSION's status and counts."""

from __future__ import annotations

import sys
from importlib import metadata
from pathlib import Path
from typing import Annotated

import typer

from asmcheck.commands.options import ProcedureOpt, RigOpt, SetOpt
from recorder.errors import AsmcheckError

PACKAGES = ("numpy", "scipy", "av", "pyarrow", "typer", "rerun-sdk", "mediapipe", "ultralytics", "torch", "torchvision")
OPENCV_DISTS = ("opencv-python-headless", "opencv-python", "opencv-contrib-python", "opencv-contrib-python-headless")


def info(
    session: Annotated[Path | None, typer.Argument(help="Describe a SESSION folder instead of the installation.", show_default=False)] = None,
    procedure: ProcedureOpt = None,
    rig: RigOpt = None,
    settings: SetOpt = None,
) -> None:
    """Show the installation (versions, OpenCV build, hand model, rig, procedure, settings, analysis steps), or describe a SESSION.

    Without a SESSION it checks the setup before a recording or an analysis: every package's version,
    the rig's cameras, the procedure's stages and actions, every setting with its meaning (the keys
    --set takes), and the procedure's template with each action's threshold. With a SESSION: its status and per-stream frame, drop and miss counts; exit code 0
    when it is complete, 1 when it is incomplete (the writer died) or was aborted.
    """
    if session is not None:
        _describe_session(session)
        return
    _describe_installation()
    _describe_configuration(procedure, rig, settings)


def _describe_session(session: Path) -> None:
    from recorder.session import open_session
    from recorder.session_summary import session_summary

    opened = open_session(session)
    typer.echo("\n".join(session_summary(opened)))
    if not opened.complete:
        raise typer.Exit(1)


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def _opencv_lines() -> list[str]:
    import cv2

    dists = [d for d in OPENCV_DISTS if _version(d) != "not installed"]
    gui = next((ln.split(":", 1)[1].strip() for ln in cv2.getBuildInformation().splitlines() if ln.strip().startswith("GUI:")), "?")
    lines = [f"  cv2             {cv2.__version__} from {', '.join(dists) or '?'} (GUI: {gui})"]
    if dists != ["opencv-python-headless"]:
        lines.append("  WARNING: expected only opencv-python-headless installed; rerun the setup (make setup)")
    return lines


def _describe_installation() -> None:
    from analysis.hands.hand_model import resolve

    typer.echo(f"asmcheck {_version('asmcheck')}  (Python {sys.version.split()[0]}, {sys.platform})")
    typer.echo("packages:")
    for dist in PACKAGES:
        typer.echo(f"  {dist:<15} {_version(dist)}")
    kinect = _version("pyk4a")
    typer.echo(f"  {'pyk4a':<15} {kinect}" + ("  (extra [kinect]: Azure Kinect capture unavailable)" if kinect == "not installed" else ""))
    for line in _opencv_lines():
        typer.echo(line)
    try:
        typer.echo(f"hand model: {resolve().describe()}")
    except AsmcheckError as exc:
        typer.echo(f"hand model: none ({exc.message})")


def _describe_configuration(procedure: Path | None, rig: Path | None, settings: list[str] | None) -> None:
    from analysis.pipeline.runner import STEPS
    from recorder.config import load_procedure, settings_table
    from recorder.rig import default_rig_path, load_rig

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
    for line in _template_lines(proc):
        typer.echo(line)
    typer.echo("analysis steps: " + " -> ".join(s.name for s in STEPS))


def _template_lines(proc) -> list[str]:
    """The procedure's template: its repetitions and each action's threshold (where stored), or why there is none."""
    from analysis.verdict.durations import describe_bound, duration_bound
    from analysis.verdict.score import model_identity
    from analysis.verdict.templates import load_template, template_dir
    from analysis.verdict.thresholds import describe, matches

    try:
        template = load_template(proc)
    except AsmcheckError as exc:
        return [f"template: unreadable ({exc})"]
    if template is None:
        return [f"template: none registered under {template_dir(proc)} (asmcheck template add S1 S2 S3)"]
    lines = [f"template: {template.folder}, {len(template.repetitions)} repetition(s): {', '.join(str(r.session) for r in template.repetitions)}"]
    if proc.settings.score.threshold is not None:
        lines.append(f"  thresholds: settings.score.threshold {proc.settings.score.threshold:g} for every action (the template's are not used)")
    score = proc.settings.score
    durations = describe_bound(duration_bound(template, score.false_alarm_rate, score.duration_bound), len(template.repetitions), score.false_alarm_rate)
    if template.thresholds is None:
        lines.append("  thresholds: none stored (registered without settings.score.model); the score step computes them from the repetitions")
        return [*lines, durations]
    stored = describe(template.thresholds)
    if score.model and Path(score.model).is_dir() and not matches(template.thresholds, score, model_identity(Path(score.model))):
        stored[0] += "; stored for other weights or settings: the score step computes them again (`asmcheck template add --force` stores new ones)"
    return [*lines, *stored, durations]
