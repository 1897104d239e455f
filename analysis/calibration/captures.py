"""Where calibration images come from: DIR/<camera>/ image folders, or a SESSION recorded in calibration mode laid out as such."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from recorder.errors import CalibrationError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def find_images(folder: Path) -> dict[str, list[Path]]:
    """Per camera subfolder, its image files (sorted); raises if there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(folder, "calibration image folder not found")
    cams = {}
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        files = sorted(p for p in sub.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if files:
            cams[sub.name] = files
    if not cams:
        raise CalibrationError(folder, "no camera subfolders with images (expected DIR/<camera>/*.png or *.jpg)")
    return cams


def session_to_capture_dir(session_path: Path, out: Path, max_captures: int = 60) -> Path:
    """Lay out a SESSION recorded in calibration mode as DIR/<camera>/NNNNNN.png captures.

    Frame sets come from the sync step's matching (nearest host timestamp); up to
    ``max_captures`` complete sets, evenly spaced over the session, are written as PNG.
    """
    from analysis.pipeline.sync import match_frame_sets
    from recorder.session import open_session

    session = open_session(session_path)
    colour = [n for n, info in session.streams.items() if info.spec.kind == "colour"]
    sets = match_frame_sets({n: session.timestamps(n).host_time_ns for n in colour}, {n: session.streams[n].spec.fps for n in colour})
    complete = np.flatnonzero(sets.complete)
    if complete.size == 0:
        raise CalibrationError(session_path, "no frame set holds a frame of every colour stream")
    chosen = complete[np.unique(np.linspace(0, complete.size - 1, min(max_captures, complete.size)).round().astype(int))]
    for name in colour:
        folder = out / session.streams[name].spec.camera
        folder.mkdir(parents=True, exist_ok=True)
        wanted = {int(sets.frame_index[name][k]): k for k in chosen}
        for i, frame in enumerate(session.frames(name, 0, max(wanted) + 1)):
            if i in wanted:
                cv2.imwrite(str(folder / f"{wanted[i]:06d}.png"), frame)
    return out


__all__ = ["IMAGE_SUFFIXES", "find_images", "session_to_capture_dir"]
