"""``asmcheck import`` and ``asmcheck export``: sessions from existing videos or image sequences, and a session's 3D keypoints out."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from asmcheck.commands.options import DepthGeometry, ForceOpt, NewSessionArg, ProcedureOpt, SessionArg, refuse_overwrite
from asmcheck.commands.progress import progress_bar


def import_session(
    session: NewSessionArg,
    calibration: Annotated[
        Path | None,
        typer.Option(help="Rig JSON, or a folder of the reference rig's .dat files (videos only); --kinect without webcams needs none.", show_default=False),
    ] = None,
    kinect: Annotated[
        Path | None,
        typer.Option(help="An Azure Kinect recording (k4arecorder .mkv): the world camera's colour and depth, factory calibration.", show_default=False),
    ] = None,
    video: Annotated[
        list[Path] | None,
        typer.Option("--video", help="A synchronised video, one per camera, in the calibration's camera order (repeatable).", show_default=False),
    ] = None,
    video_offset: Annotated[
        float, typer.Option("--video-offset", help="With --kinect: seconds added to the webcam videos' own timestamps (their time 0 in the recording's time).")
    ] = 0.0,
    images: Annotated[
        list[str] | None,
        typer.Option(
            "--images",
            help="A camera's colour images, one source per camera in the calibration's order (repeatable): a folder (its .jpg and .png files) "
            "or a quoted glob such as 'DIR/color_*.jpg'; files in name order.",
            show_default=False,
        ),
    ] = None,
    depth: Annotated[Path | None, typer.Option(help="16-bit depth video registered to the first camera.", show_default=False)] = None,
    depth_images: Annotated[str | None, typer.Option(help="16-bit depth PNGs in mm (a folder or a quoted glob), for --images.", show_default=False)] = None,
    depth_camera: Annotated[str | None, typer.Option(help="Rig camera the depth images belong to (default: the first).", show_default=False)] = None,
    depth_geometry: Annotated[
        DepthGeometry, typer.Option(help="registered: depth images aligned to that camera's colour pixels; depth_camera: in the rig's depth camera of it.")
    ] = DepthGeometry.registered,
    fps: Annotated[float | None, typer.Option(help="Frame rate of image sequences (--images).", show_default=False)] = None,
    unit_m: Annotated[float, typer.Option("--unit-m", help="Metres per translation unit of a .dat calibration.")] = 1.0,
    procedure: ProcedureOpt = None,
) -> None:
    """Build a SESSION from an Azure Kinect recording (+ webcam videos), synchronised videos or image sequences and a calibration,
    so they can be analysed (`asmcheck analyze SESSION`)."""
    from recorder.config import load_procedure
    from recorder.image_import import import_images
    from recorder.importer import import_videos
    from recorder.kinect_import import import_kinect

    _check_sources(kinect, video, images, calibration, depth, depth_images, fps)
    bar = progress_bar("import")
    task = bar.add_task("import", total=None)

    def progress(done: int, total: int) -> None:
        bar.start()  # on the first frame: a refused import draws no bar above its error line
        bar.update(task, completed=done, total=total)

    proc = load_procedure(procedure)
    try:
        if kinect is not None:
            out = import_kinect(session, kinect, video or [], calibration, video_offset, proc, progress=progress)
        elif images:
            out = import_images(session, images, calibration, fps, depth_images, depth_camera, depth_geometry.value, proc, progress=progress)
        else:
            out = import_videos(session, video, calibration, depth, unit_m, proc, progress=progress)
    finally:
        bar.stop()
    typer.echo(f"wrote {out}")


def _check_sources(kinect, video, images, calibration, depth, depth_images, fps) -> None:
    """One kind of source, with the options that belong to it (AsmcheckError, exit code 2, otherwise)."""
    from recorder.errors import AsmcheckError

    if kinect is not None:
        if images or depth is not None or depth_images is not None or fps is not None:
            raise AsmcheckError(kinect, "--kinect brings its own depth and frame rate: give webcams with --video, not --images, --depth or --fps")
        return
    if bool(video) == bool(images):
        raise AsmcheckError(None, "give --kinect FILE.mkv, --video (videos) or --images (image sequences), one per camera")
    if calibration is None:
        raise AsmcheckError(None, "give --calibration RIG.json")
    if images and depth is not None:
        raise AsmcheckError(None, "--depth is a depth video: with --images give --depth-images")
    if video and (depth_images is not None or fps is not None):
        raise AsmcheckError(None, "--depth-images and --fps belong to --images; with --video give --depth")
    if images and fps is None:
        raise AsmcheckError(None, "--images needs --fps (image files carry no frame times)")


def export_keypoints(
    session: SessionArg,
    csv: Annotated[Path, typer.Option("--csv", help="CSV file to write: one row per frame set, `<joint>_x_m` ... columns (smoothed 3D keypoints).")],
    force: ForceOpt = False,
) -> None:
    """Export an analysed session's 3D hand keypoints, e.g. for a spreadsheet or another tool."""
    from analysis.hands.keypoints3d import export_csv

    refuse_overwrite(csv, force)
    typer.echo(f"wrote {export_csv(session, csv)}")
