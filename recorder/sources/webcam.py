"""UVC webcams through OpenCV (V4L2 on Linux): MJPG, fixed exposure and focus where the camera allows."""

from __future__ import annotations

import logging
import os
import sys
import time
from types import ModuleType
from typing import Any

import cv2

from recorder.session import StreamSpec
from recorder.sources.base import Frame, Source, SourceError, SourceFailed

logger = logging.getLogger(__name__)


SELECT_TIMEOUT_S = 2


class WebcamSource(Source):
    """A UVC webcam through OpenCV (V4L2 on Linux): MJPG, fixed exposure and focus where it allows.

    Parameters
    ----------
    name
        Rig camera name.
    index
        Device index (``/dev/videoN``).
    width, height, fps
        What to ask the camera for; the camera's answer must match, or opening fails.
    exposure
        Fixed exposure in the driver's units (V4L2: 100 microseconds); ``None`` leaves auto exposure on.
    focus
        Fixed focus in the driver's units; ``None`` leaves autofocus on.
    cv
        The ``cv2`` module (tests pass a stand-in).
    """

    def __init__(
        self,
        name: str,
        index: int,
        width: int,
        height: int,
        fps: float = 30.0,
        exposure: float | None = None,
        focus: float | None = None,
        cv: ModuleType | None = None,
    ) -> None:
        self.name = name
        self.index = index
        self.width, self.height, self.fps = width, height, fps
        self.exposure, self.focus = exposure, focus
        self.cv = cv2 if cv is None else cv
        self._cap: Any = None
        self.settings_applied: dict[str, bool] = {}

    def open(self) -> tuple[StreamSpec, ...]:
        cv = self.cv
        # V4L2 waits this long in select() for a frame before read() fails (OpenCV's default: 10 s;
        # read once per process, so set before the first capture opens).
        os.environ.setdefault("OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT", str(SELECT_TIMEOUT_S))
        backend = cv.CAP_V4L2 if sys.platform.startswith("linux") else cv.CAP_ANY
        cap = cv.VideoCapture(self.index, backend)
        if not cap.isOpened():
            cap.release()
            raise SourceError(None, f"webcam {self.index} ({self.name}) could not be opened: is it connected, and free?")
        wanted = [
            ("fourcc MJPG", cv.CAP_PROP_FOURCC, cv.VideoWriter_fourcc(*"MJPG")),
            ("width", cv.CAP_PROP_FRAME_WIDTH, self.width),
            ("height", cv.CAP_PROP_FRAME_HEIGHT, self.height),
            ("fps", cv.CAP_PROP_FPS, self.fps),
            ("buffer size 1", cv.CAP_PROP_BUFFERSIZE, 1),
        ]
        if self.exposure is not None:
            wanted += [("manual exposure", cv.CAP_PROP_AUTO_EXPOSURE, 1), ("exposure", cv.CAP_PROP_EXPOSURE, self.exposure)]
        if self.focus is not None:
            wanted += [("autofocus off", cv.CAP_PROP_AUTOFOCUS, 0), ("focus", cv.CAP_PROP_FOCUS, self.focus)]
        for label, prop, value in wanted:
            self.settings_applied[label] = bool(cap.set(prop, value))
            if not self.settings_applied[label]:
                logger.warning("webcam %s (%s): the camera refused %s", self.index, self.name, label)
        got = (int(cap.get(cv.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv.CAP_PROP_FRAME_HEIGHT)))
        if got != (self.width, self.height):
            cap.release()
            raise SourceError(None, f"webcam {self.index} ({self.name}) gives {got[0]}x{got[1]}, the rig calibration needs {self.width}x{self.height}")
        self._cap = cap
        return (StreamSpec(self.name, "colour", self.name, self.width, self.height, self.fps),)

    def read(self, timeout_s: float) -> list[Frame]:
        if self._cap is None:
            raise SourceFailed(f"{self.name}: not open")
        ok, image = self._cap.read()  # V4L2 blocks until a frame or its own select() timeout
        arrival = time.monotonic_ns()
        if not ok or image is None:
            raise SourceFailed(f"webcam {self.index} ({self.name}) stopped delivering frames")
        if image.shape != (self.height, self.width, 3):
            raise SourceFailed(f"webcam {self.index} ({self.name}) delivered a {image.shape} frame, expected ({self.height}, {self.width}, 3)")
        return [Frame(self.name, image, arrival)]

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def describe(self) -> str:
        return f"{self.name}: webcam {self.index}, {self.width}x{self.height} MJPG at {self.fps:g} fps"


__all__ = ["SELECT_TIMEOUT_S", "WebcamSource"]
