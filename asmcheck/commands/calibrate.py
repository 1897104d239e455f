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
    SquareOpt,
    check_writable,
    defaults_to,
    refuse_overwrite,
)
from asmcheck.commands.progress import progress_bar
from recorder.errors import AsmcheckError

app = typer.Typer(
    cls=defaults_to("run"),
    help="Calibrate the rig from chessboard or ChArUco images or videos (`asmcheck calibrate DIR ...`), or import / export other rig formats.",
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
            help="DIR with one subfolder of images per camera (its name is the camera name), synchronised videos `DIR/<camera>.mp4`, "
            "or images `DIR/<camera><number>.jpg`; equal names, or equal numbers after a camera prefix, are one synchronised capture.",
            show_default=False,
        ),
    ],
    pattern: Annotated[
        str | None, typer.Option(help="Chessboard: inner corners, COLSxROWS (9x6: a board of 10 x 7 squares). Default 9x6.", show_default=False)
    ] = None,
    square_mm: SquareOpt = 25.0,
    board: Annotated[
        str, typer.Option(help="chessboard (its inner corners in --pattern) or charuco:COLSxROWS (squares across and down, e.g. charuco:4x5).")
    ] = "chessboard",
    marker_mm: Annotated[float | None, typer.Option(help="ChArUco: edge of one ArUco marker, mm.", show_default=False)] = None,
    dictionary: Annotated[str, typer.Option(help="ChArUco: OpenCV's ArUco dictionary, e.g. DICT_4X4_1000, DICT_5X5_100.")] = "DICT_4X4_50",
    inverted: Annotated[bool, typer.Option(help="ChArUco: the board is printed white on black (caliscope's inverted boards).")] = False,
    frames: Annotated[
        int | None,
        typer.Option(
            help="Videos: frames sampled evenly from each, the same frame numbers in every video (default 50); a SESSION: frame sets "
            "sampled evenly (default 60). Not for image folders, whose images are all used.",
            show_default=False,
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(help="Rig JSON to write (default: `<DIR name>.json`, or `<DIR name>_intrinsics.json`, in the working directory).", show_default=False),
    ] = None,
    intrinsics_only: Annotated[
        bool, typer.Option(help="Calibrate each camera's intrinsics only (writes an intrinsics file, not a rig), e.g. before the cameras are mounted.")
    ] = False,
    world: WorldOpt = None,
    model: Annotated[
        DistortionModel,
        typer.Option(
            help="Distortion model: standard (k1 k2 p1 p2 k3), rational (8 coefficients, for wide-angle lenses) "
            "or radial (k1 k2, square pixels: for few views of a small board)."
        ),
    ] = DistortionModel.standard,
    initial: Annotated[
        Path | None, typer.Option(help="Start intrinsics from this rig or intrinsics file (e.g. the Kinect's factory calibration).", show_default=False)
    ] = None,
    min_images: Annotated[int, typer.Option(help="Never drop a camera below this many images (the report warns below 10).")] = 6,
    blur_ratio: Annotated[float, typer.Option(help="Reject a board whose Laplacian variance is below this share of the camera's median.")] = 0.35,
    outlier_px: Annotated[float, typer.Option(help="Drop images whose reprojection RMS exceeds max(this, 3 x median).")] = 1.0,
    force: ForceOpt = False,
) -> None:
    """Calibrate intrinsics and extrinsics from a chessboard or ChArUco board; print and write a quality report.

    Blurred boards and images with a high reprojection error are dropped first; the report beside the rig
    (`<rig>.calibration_report.json`) gives each camera's RMS in pixels and the warnings.
    """
    import json
    from dataclasses import replace

    from analysis.calibration.boards import CalibSettings
    from analysis.calibration.calibrate import calibrate_rig
    from analysis.calibration.charuco import CharucoSpec, parse_board
    from analysis.calibration.intrinsics_file import intrinsics_to_dict, load_initial_intrinsics
    from analysis.calibration.report import report_lines
    from recorder.rig import save_rig
    from recorder.sim.calibration import parse_pattern

    kind, squares = parse_board(board)
    charuco = None
    if kind == "charuco":
        if marker_mm is None:
            raise AsmcheckError(None, f"--board {board}: give the marker size with --marker-mm")
        charuco = CharucoSpec(squares[0], squares[1], square_mm, marker_mm, dictionary, inverted)
        if pattern is not None:
            raise AsmcheckError(None, f"--pattern is for a chessboard; --board {board} gives the ChArUco board's squares")
    elif marker_mm is not None or inverted:
        raise AsmcheckError(None, "--marker-mm and --inverted are for a ChArUco board (--board charuco:COLSxROWS)")
    if squares != (0, 0) and pattern is not None:
        raise AsmcheckError(None, f"--board {board} and --pattern {pattern}: give the chessboard's corners once")
    grid = parse_pattern(pattern or "9x6" if squares == (0, 0) else f"{squares[0]}x{squares[1]}")
    settings = CalibSettings(
        grid, square_mm, model.value, min_images, blur_ratio, outlier_px, world, intrinsics_only=intrinsics_only, charuco=charuco, frames=frames
    )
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
        summary = {k: result.report[k] for k in ("board_description", "pattern", "square_mm", "model", "extrinsics", "board", "warnings")}
        summary["rms_px"] = {c: v["rms_px"] for c, v in result.report["cameras"].items()}
        save_rig(replace(result.rig, metadata={"calibration_report": summary}), target)
    report_path.write_text(json.dumps(result.report, indent=2) + "\n", encoding="utf-8")
    typer.echo(f"wrote {target} and {report_path}")


@app.command("import")
def calibrate_import(
    source: Annotated[Path, typer.Argument(help="The other file (or, for dat, the folder of .dat files).", show_default=False)],
    fmt: Annotated[
        ImportFormat,
        typer.Option("--format", help="anipose (aniposelib TOML) | caliscope (camera_array.toml) | opencv (YAML) | dat (the reference rig's text files)"),
    ],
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
    from recorder.rig_formats import parse_size, rig_from_anipose, rig_from_caliscope, rig_from_dat, rig_from_opencv_yaml

    refuse_overwrite(out, force)
    wh = parse_size(size) if size else None
    if fmt is ImportFormat.caliscope and unit_m is not None:
        raise AsmcheckError(source, "caliscope's translations are in metres: --unit-m does not apply")
    if fmt is ImportFormat.anipose:
        rig = rig_from_anipose(source, 0.001 if unit_m is None else unit_m, world)
    elif fmt is ImportFormat.caliscope:
        rig = rig_from_caliscope(source, world)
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
    fmt: Annotated[ExportFormat, typer.Option("--format", help="anipose (aniposelib TOML) | caliscope (camera_array.toml) | opencv (YAML)")],
    out: Annotated[Path, typer.Option(help="File to write.")],
    unit_m: UnitOpt = None,
    force: ForceOpt = False,
) -> None:
    """Export an asmcheck rig to another calibration format (for tools that read aniposelib or OpenCV files)."""
    from recorder.rig import load_rig
    from recorder.rig_formats import rig_to_anipose, rig_to_caliscope, write_opencv_yaml

    refuse_overwrite(out, force)
    rig = load_rig(rig_path)
    if fmt is ExportFormat.caliscope:
        if unit_m is not None:
            raise AsmcheckError(out, "caliscope's translations are in metres: --unit-m does not apply")
        rms = rig.metadata.get("calibration_report", {}).get("rms_px", {})
        out.write_text(rig_to_caliscope(rig, rms), encoding="utf-8")
    elif fmt is ExportFormat.anipose:
        out.write_text(rig_to_anipose(rig, 0.001 if unit_m is None else unit_m), encoding="utf-8")
    else:
        write_opencv_yaml(rig, out, 1.0 if unit_m is None else unit_m)
    typer.echo(f"wrote {out}")
