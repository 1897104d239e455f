"""Calibration capture during recording: save a synchronised image set whenever the board is held still.

``asmcheck record SESSION --calibration`` records the streams as usual (nothing is lost) and, in the
main loop, watches the newest frame of every colour stream: when a chessboard is found in enough
views and its corners have moved less than ``still_px`` for ``still_s`` seconds, one image per
camera goes to ``SESSION/captures/<camera>/NNNNNN.png``, the layout ``asmcheck calibrate`` reads
(equal names across camera folders are one synchronised capture). The next set is saved only after
the board has moved on, so one pose gives one capture.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from recorder.guidance import Trigger

logger = logging.getLogger(__name__)

NS = 1_000_000_000


def find_board(image: np.ndarray, pattern: tuple[int, int], detect_width: int = 640) -> np.ndarray | None:
    """Chessboard inner corners ``(N, 2)`` px in full-image coordinates, or ``None`` when not found.

    Detection runs on a copy scaled to at most ``detect_width`` pixels wide (fast enough for live use).
    """
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    f = min(1.0, detect_width / grey.shape[1])
    small = cv2.resize(grey, None, fx=f, fy=f, interpolation=cv2.INTER_AREA) if f < 1.0 else grey
    found, corners = cv2.findChessboardCorners(small, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK)
    if not found:
        return None
    return corners.reshape(-1, 2) / f


class CalibrationCapture:
    """Observer of a recording that saves still, synchronised chessboard views.

    Parameters
    ----------
    out
        Folder for ``<camera>/NNNNNN.png``.
    cameras
        Colour stream name -> rig camera name, for every camera to save.
    pattern
        Inner corners (columns, rows).
    min_views
        Views that must see the board (default: all of them).
    still_px
        Largest corner movement between looks that still counts as held still, full-image pixels.
    still_s
        How long the board must be still.
    move_px
        Mean corner movement since the last saved set before the next one is saved.
    on_capture
        Called with ``(index, views)`` after each saved set.
    """

    def __init__(
        self,
        out: Path,
        cameras: Mapping[str, str],
        pattern: tuple[int, int],
        min_views: int | None = None,
        still_px: float = 3.0,
        still_s: float = 0.5,
        move_px: float = 40.0,
        on_capture: Callable[[int, Sequence[str]], None] | None = None,
    ) -> None:
        self.out = Path(out)
        self.cameras = dict(cameras)
        self.pattern = pattern
        self.min_views = len(self.cameras) if min_views is None else min_views
        if not 1 <= self.min_views <= len(self.cameras):
            raise ValueError(f"min_views must be 1..{len(self.cameras)}, got {self.min_views}")
        self.still_px, self.still_s, self.move_px = still_px, still_s, move_px
        self.on_capture = on_capture
        self.saved = 0
        self._previous: dict[str, np.ndarray] | None = None
        self._still_since: int | None = None
        self._last_saved: dict[str, np.ndarray] = {}

    def on_frame_set(self, host_time_ns: int, images: Mapping[str, np.ndarray]) -> Sequence[Trigger]:
        """Look for the board in the newest frames; save a set when it has been held still."""
        found = {}
        for stream in self.cameras:
            if stream in images:
                corners = find_board(images[stream], self.pattern)
                if corners is not None:
                    found[stream] = corners
        if len(found) < self.min_views:
            self._previous, self._still_since = None, None
            return ()
        prev = self._previous
        still = prev is not None and set(prev) == set(found) and all(np.abs(found[s] - prev[s]).max() <= self.still_px for s in found)
        self._previous = found
        if not still:
            self._still_since = host_time_ns
            return ()
        assert self._still_since is not None
        if host_time_ns - self._still_since < self.still_s * NS:
            return ()
        if self._last_saved and set(self._last_saved) == set(found):
            moved = np.mean([np.linalg.norm(found[s] - self._last_saved[s], axis=1).mean() for s in found])
            if moved < self.move_px:
                return ()
        self._save(images, found)
        return ()

    def _save(self, images: Mapping[str, np.ndarray], found: Mapping[str, np.ndarray]) -> None:
        name = f"{self.saved:06d}.png"
        for stream, camera in self.cameras.items():
            if stream in found:
                folder = self.out / camera
                folder.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(folder / name), images[stream])
        self._last_saved = dict(found)
        views = [self.cameras[s] for s in found]
        logger.info("calibration capture %d: %s", self.saved, ", ".join(views))
        if self.on_capture is not None:
            self.on_capture(self.saved, views)
        self.saved += 1

    def on_event(self, record: Mapping[str, Any]) -> None:
        """Events do not concern calibration capture."""

    def close(self) -> None:
        """Nothing to release."""


__all__ = ["CalibrationCapture", "find_board"]
