"""``asmcheck calibrate``: the rig from chessboard images, and rigs read from or written to other calibration formats."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from asmcheck.commands.options import (
    DistortionModel,
    ExportFormat,
    ForceOpt,
    ImportFormat,
    PatternOpt,
    SquareOpt,
    check_writable,
    defaults_to,
    refuse_overwrite,
)
from asmcheck.commands.progress import progress_bar
from recorder.errors import AsmcheckError

app = typer.Typer(
    cls=defaults_to("run"),
    help="Calibrate the rig from chessboard images (`asmcheck calibrate DIR ...`), or import / export other rig formats.",
    no_args_is_help=True,
)

UnitOpt = Annotated[
    float | None, typer.Option("--unit-m", help="Metres per translation unit in the other file (default: 0.001 for anipose, 1 otherwise).", show_default=False)
]
WorldOpt = Annotated[str | None, typer.Option("--world", help="Camera whose frame is the world frame (default: the first).", show_default=False)]


@app.command("run")
def calibrate_run(
    folder: Annotated[
        Path,
        typer.Argument(
            help="DIR with one subfolder per camera (its name is the camera name); equal file names across subfolders are one synchronised capture.",
            show_default=False,
        ),
    ],
    pattern: PatternOpt = "9x6",
    square_mm: SquareOpt = 25.0,
    out: Annotated[
        Path | None,
        typer.Option(help="Rig JSON to write (default: <DIR name>.json, or <DIR name>_intrinsics.json, in the working directory).", show_default=False),
    ] = None,
    intrinsics_only: Annotated[
        bool, typer.Option(help="Calibrate each camera's intrinsics only (writes an intrinsics file, not a rig), e.g. before the cameras are mounted.")
    ] = False,
    world: WorldOpt = None,
    model: Annotated[
        DistortionModel, typer.Option(help="Distortion model: standard (k1 k2 p1 p2 k3) or rational (8 coefficients, for wide-angle lenses).")
    ] = DistortionModel.standard,
    initial: Annotated[
        Path | None, typer.Option(help="Start intrinsics from this rig or intrinsics file (e.g. the Kinect's factory calibration).", show_default=False)
    ] = None,
    min_images: Annotated[int, typer.Option(help="Never drop a camera below this many images.")] = 8,
    blur_ratio: Annotated[float, typer.Option(help="Reject a board whose Laplacian variance is below this share of the camera's median.")] = 0.35,
    outlier_px: Annotated[float, typer.Option(help="Drop images whose reprojection RMS exceeds max(this, 3 x median).")] = 1.0,
    force: ForceOpt = False,
) -> None:
    """Calibrate intrinsics and extrinsics from chessboard images; print and write a quality report.

    Blurred boards and images with a high reprojection error are dropped first; the report beside the rig
    (<rig>.calibration_report.json) gives each camera's RMS in pixels and the warnings.
    """
    import json
    from dataclasses import replace

    from analysis.calibration.boards import CalibSettings
    from analysis.calibration.calibrate import calibrate_rig
    from analysis.calibration.intrinsics_file import intrinsics_to_dict, load_initial_intrinsics
    from analysis.calibration.report import report_lines
    from recorder.rig import save_rig
    from recorder.sim.calibration import parse_pattern

    settings = CalibSettings(parse_pattern(pattern), square_mm, model.value, min_images, blur_ratio, outlier_px, world, intrinsics_only=intrinsics_only)
    target = out if out is not None else Path(f"{folder.resolve().name}{'_intrinsics' if intrinsics_only else ''}.json")
    report_path = target.with_name(f"{target.stem}.calibration_report.json")
    refuse_overwrite(target, force)
    check_writable(target)
    start = load_initial_intrinsics(initial) if initial is not None else None
    with progress_bar("detect") as bar:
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
        save_rig(replace(result.rig, metadata={"calibration_report": summary}), target)
    report_path.write_text(json.dumps(result.report, indent=2) + "\n", encoding="utf-8")
    typer.echo(f"wrote {target} and {report_path}")


@app.command("import")
def calibrate_import(
    source: Annotated[Path, typer.Argument(help="The other file (or, for dat, the folder of .dat files).", show_default=False)],
    fmt: Annotated[ImportFormat, typer.Option("--format", help="anipose (aniposelib TOML) | opencv (YAML) | dat (the reference rig's text files)")],
    out: Annotated[Path, typer.Option(help="Rig JSON to write.")],
    unit_m: UnitOpt = None,
    size: Annotated[
        str | None, typer.Option(help="Image size WxH where the format does not store it (dat, OpenCV's stereo layout).", show_default=False)
    ] = None,
    world: WorldOpt = None,
    force: ForceOpt = False,
) -> None:
    """Import a rig from another calibration format into asmcheck's rig JSON (to analyse with a calibration made elsewhere)."""
    from recorder.rig import save_rig
    from recorder.rig_formats import parse_size, rig_from_anipose, rig_from_dat, rig_from_opencv_yaml

    refuse_overwrite(out, force)
    wh = parse_size(size) if size else None
    if fmt is ImportFormat.anipose:
        rig = rig_from_anipose(source, 0.001 if unit_m is None else unit_m, world)
    elif fmt is ImportFormat.opencv:
        rig = rig_from_opencv_yaml(source, 1.0 if unit_m is None else unit_m, world, size=wh)
    else:
        if wh is None:
            raise AsmcheckError(source, "the .dat format stores no image size: give --size WxH")
        if unit_m is None:
            raise AsmcheckError(source, "the .dat translations are in the calibration board's units: give --unit-m (metres per unit)")
        rig = rig_from_dat(source, wh, unit_m, world)
    save_rig(rig, out)
    typer.echo(f"wrote {out}: {', '.join(rig.names)} (world = {rig.world_camera})")


@app.command("export")
def calibrate_export(
    rig_path: Annotated[Path, typer.Argument(help="asmcheck rig JSON.", show_default=False)],
    fmt: Annotated[ExportFormat, typer.Option("--format", help="anipose (aniposelib TOML) | opencv (YAML)")],
    out: Annotated[Path, typer.Option(help="File to write.")],
    unit_m: UnitOpt = None,
    force: ForceOpt = False,
) -> None:
    """Export an asmcheck rig to another calibration format (for tools that read aniposelib or OpenCV files)."""
    from recorder.rig import load_rig
    from recorder.rig_formats import rig_to_anipose, write_opencv_yaml

    refuse_overwrite(out, force)
    rig = load_rig(rig_path)
    if fmt is ExportFormat.anipose:
        out.write_text(rig_to_anipose(rig, 0.001 if unit_m is None else unit_m), encoding="utf-8")
    else:
        write_opencv_yaml(rig, out, 1.0 if unit_m is None else unit_m)
    typer.echo(f"wrote {out}")
