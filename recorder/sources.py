"""Capture sources: the Azure Kinect (pyk4a), webcams (OpenCV), the simulator and replay of files.

A source is one physical device: it delivers one or more streams (the Kinect gives colour and
registered depth from one capture). :meth:`Source.read` blocks for at most ``timeout_s`` and
returns the frames of one capture, each stamped with the host monotonic clock when it reached
the host, plus the device's own timestamp where the device has a clock. The recorder runs every
source in its own thread, so a slow or stuck device never blocks the others.

Device SDKs stay thin here and are imported only when such a source is opened (``pyk4a`` is the
``[kinect]`` extra). Tests drive the device code with stand-ins that follow pyk4a's and
``cv2.VideoCapture``'s APIs; nothing here has run on a real Kinect or webcam (see the README).
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import cv2
import numpy as np

from recorder.errors import AsmcheckError
from recorder.rig import Rig
from recorder.session import StreamSpec

logger = logging.getLogger(__name__)

NS = 1_000_000_000


class SourceError(AsmcheckError):
    """A source cannot be opened or configured (camera missing, wrong size, bad spec)."""


class SourceTimeout(Exception):  # noqa: N818 - a signal between a source and its capture thread, not a user error
    """No frame arrived within the read timeout (the device may still recover)."""


class SourceFailed(Exception):  # noqa: N818 - a signal between a source and its capture thread, not a user error
    """The device stopped delivering for good (unplugged, driver error)."""


class SourceEnded(Exception):  # noqa: N818 - a signal between a source and its capture thread, not a user error
    """A finite source (a replay, the simulated assembly) has delivered everything it has."""


@dataclass(frozen=True)
class Frame:
    """One captured frame.

    Attributes
    ----------
    stream
        Stream name (``kinect``, ``kinect_depth``, ``left``, ...).
    image
        BGR uint8 ``(H, W, 3)`` or depth uint16 ``(H, W)`` millimetres (0 = invalid).
    arrival_ns
        Host monotonic clock when the frame reached the host, int nanoseconds.
    device_time_ns
        The device's own timestamp, nanoseconds of its clock; ``None`` where it has none.
    """

    stream: str
    image: np.ndarray
    arrival_ns: int
    device_time_ns: int | None = None


class Source(ABC):
    """One capture device. Open it, read captures, close it."""

    #: Name of the device (the rig camera it feeds).
    name: str
    #: True when frames carry device timestamps that should be mapped onto the host clock.
    has_device_clock: bool = False

    @abstractmethod
    def open(self) -> tuple[StreamSpec, ...]:
        """Open the device and return the streams it will deliver; raise :class:`SourceError` if it is missing."""

    @abstractmethod
    def read(self, timeout_s: float) -> list[Frame]:
        """Frames of the next capture; raise :class:`SourceTimeout` or :class:`SourceFailed`."""

    @abstractmethod
    def close(self) -> None:
        """Release the device (safe to call twice)."""

    def device_files(self) -> dict[str, bytes]:
        """Extra files to store in the session (e.g. the Kinect's factory calibration)."""
        return {}

    def describe(self) -> str:
        """One line for the terminal."""
        return self.name


# --- Azure Kinect ----------------------------------------------------------------------------

KINECT_DEPTH_MODES = ("NFOV_UNBINNED", "NFOV_2X2BINNED", "WFOV_2X2BINNED", "WFOV_UNBINNED")
KINECT_COLOUR_RESOLUTIONS = {"720P": (1280, 720), "1080P": (1920, 1080), "1440P": (2560, 1440), "1536P": (2048, 1536), "2160P": (3840, 2160)}
KINECT_FPS = (5, 15, 30)


class KinectSource(Source):
    """Azure Kinect (or any K4A-compatible device pyk4a opens): colour and depth registered to colour.

    Parameters
    ----------
    name
        Rig camera name of the Kinect's colour camera.
    device_id
        K4A device index.
    fps
        5, 15 or 30.
    depth_mode
        One of :data:`KINECT_DEPTH_MODES` (default NFOV unbinned).
    resolution
        Colour resolution key of :data:`KINECT_COLOUR_RESOLUTIONS`.
    sdk
        The ``pyk4a`` module; default: imported on :meth:`open` (tests pass a stand-in).
    """

    has_device_clock = True

    def __init__(
        self,
        name: str = "kinect",
        device_id: int = 0,
        fps: int = 30,
        depth_mode: str = "NFOV_UNBINNED",
        resolution: str = "1080P",
        sdk: ModuleType | None = None,
    ) -> None:
        if depth_mode not in KINECT_DEPTH_MODES:
            raise SourceError(None, f"Kinect depth mode {depth_mode!r}: expected one of {', '.join(KINECT_DEPTH_MODES)}")
        if resolution not in KINECT_COLOUR_RESOLUTIONS:
            raise SourceError(None, f"Kinect colour resolution {resolution!r}: expected one of {', '.join(KINECT_COLOUR_RESOLUTIONS)}")
        if fps not in KINECT_FPS or (fps == 30 and (resolution == "2160P" or depth_mode == "WFOV_UNBINNED")):
            raise SourceError(None, f"Kinect fps {fps} is not possible with {resolution} colour and {depth_mode} depth")
        self.name = name
        self.device_id = device_id
        self.fps = fps
        self.depth_mode = depth_mode
        self.resolution = resolution
        self._sdk = sdk
        self._k4a: Any = None
        self._calibration_raw = ""

    def open(self) -> tuple[StreamSpec, ...]:
        sdk = self._sdk
        if sdk is None:
            try:
                sdk = importlib.import_module("pyk4a")
            except ImportError:
                raise SourceError(None, "Kinect capture needs pyk4a and the Azure Kinect SDK: pip install 'asmcheck[kinect]'") from None
            self._sdk = sdk
        if sdk.connected_device_count() <= self.device_id:
            raise SourceError(None, f"no Azure Kinect with device id {self.device_id} is connected ({sdk.connected_device_count()} found)")
        config = sdk.Config(
            color_resolution=getattr(sdk.ColorResolution, f"RES_{self.resolution}"),
            color_format=sdk.ImageFormat.COLOR_BGRA32,
            depth_mode=getattr(sdk.DepthMode, self.depth_mode),
            camera_fps=getattr(sdk.FPS, f"FPS_{self.fps}"),
            synchronized_images_only=True,
        )
        k4a = sdk.PyK4A(config=config, device_id=self.device_id)
        try:
            k4a.start()
        except sdk.K4AException as exc:
            raise SourceError(None, f"Azure Kinect {self.device_id} did not start: {exc}") from None
        self._k4a = k4a
        self._calibration_raw = k4a.calibration_raw
        width, height = KINECT_COLOUR_RESOLUTIONS[self.resolution]
        logger.info("Kinect %s (serial %s) started: %s colour, %s depth, %d fps", self.device_id, k4a.serial, self.resolution, self.depth_mode, self.fps)
        return (
            StreamSpec(self.name, "colour", self.name, width, height, float(self.fps)),
            StreamSpec(f"{self.name}_depth", "depth", self.name, width, height, float(self.fps)),
        )

    def read(self, timeout_s: float) -> list[Frame]:
        sdk = self._sdk
        if self._k4a is None or sdk is None:
            raise SourceFailed(f"{self.name}: not open")
        try:
            capture = self._k4a.get_capture(timeout=max(1, round(timeout_s * 1000)))
        except sdk.K4ATimeoutException:
            raise SourceTimeout(f"{self.name}: no capture within {timeout_s:g} s") from None
        except sdk.K4AException as exc:
            raise SourceFailed(f"{self.name}: {exc}") from None
        arrival = time.monotonic_ns()
        colour, depth = capture.color, capture.transformed_depth
        if colour is None or depth is None:
            raise SourceTimeout(f"{self.name}: capture without colour or depth")
        bgr = cv2.cvtColor(colour, cv2.COLOR_BGRA2BGR)
        return [
            Frame(self.name, bgr, arrival, int(capture.color_timestamp_usec) * 1000),
            Frame(f"{self.name}_depth", np.ascontiguousarray(depth, dtype=np.uint16), arrival, int(capture.depth_timestamp_usec) * 1000),
        ]

    def close(self) -> None:
        if self._k4a is not None:
            try:
                self._k4a.stop()
            except self._sdk.K4AException as exc:  # type: ignore[union-attr]
                logger.warning("Kinect %s did not stop cleanly: %s", self.device_id, exc)
            self._k4a = None

    def device_files(self) -> dict[str, bytes]:
        return {f"devices/{self.name}.factory_calibration.json": self._calibration_raw.encode("utf-8")} if self._calibration_raw else {}

    def describe(self) -> str:
        return f"{self.name}: Azure Kinect {self.device_id}, {self.resolution} colour + {self.depth_mode} depth registered to colour, {self.fps} fps"


# --- webcams ---------------------------------------------------------------------------------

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


# --- the simulator as a live source -----------------------------------------------------------


class SimClock:
    """The shared start of a simulated station, so every simulated camera runs on one timeline."""

    def __init__(self) -> None:
        self.start_ns: int | None = None

    def start(self) -> int:
        """Host time of session time 0 (set by the first camera that asks)."""
        if self.start_ns is None:
            self.start_ns = time.monotonic_ns()
        return self.start_ns


class SimSource(Source):
    """One camera of the simulated station, at real-time pace.

    Frames are due at the simulation's planned capture times (the camera's rate, phase and
    jitter). When rendering falls behind, frames whose time has passed are lost, as a real camera's
    are when nobody reads them. The simulated Kinect has a device clock that drifts
    (``kinect_drift_ppm`` of :class:`~recorder.sim.station.SimOptions`).

    Parameters
    ----------
    sim
        A planned simulation (:func:`recorder.sim.station.build_simulation`).
    name
        Camera name in ``sim.rig``.
    clock
        The shared start; every camera of one station uses the same.
    loop
        Start the assembly again after its end (for long benchmarks); otherwise the source ends.
    """

    def __init__(self, sim: Any, name: str, clock: SimClock, loop: bool = False) -> None:
        from recorder.sim.station import LiveSensor

        self.sim = sim
        self.name = name
        self.clock = clock
        self.loop = loop
        self.camera = sim.rig[name]
        self.has_device_clock = self.camera.kind == "rgbd"
        self.sensor = LiveSensor(sim, name)
        self._due = (sim.times[name] - sim.start_ns).astype(np.int64)
        self._period = round(NS / sim.options.fps)
        self._span = int(self._due[-1]) + self._period
        self._next = 0
        self._open = False

    def open(self) -> tuple[StreamSpec, ...]:
        cam, fps = self.camera, self.sim.options.fps
        self._open = True
        specs = [StreamSpec(cam.name, "colour", cam.name, cam.width, cam.height, fps)]
        if cam.kind == "rgbd":
            specs.append(StreamSpec(f"{cam.name}_depth", "depth", cam.name, cam.width, cam.height, fps))
        return tuple(specs)

    def _due_ns(self, k: int) -> int:
        n = len(self._due)
        return int(self._due[k % n]) + (k // n) * self._span

    def read(self, timeout_s: float) -> list[Frame]:
        if not self._open:
            raise SourceFailed(f"{self.name}: not open")
        start = self.clock.start()
        now = time.monotonic_ns() - start
        n = len(self._due)
        # Skip frames captured while nobody was reading (keep the newest one that is due).
        while self._next + 1 < (n if not self.loop else sys.maxsize) and self._due_ns(self._next + 1) <= now:
            self._next += 1
        if not self.loop and self._next >= n:
            raise SourceEnded(f"{self.name}: the simulated assembly is over")
        due = self._due_ns(self._next)
        wait_ns = due - now
        if wait_ns > timeout_s * NS:
            time.sleep(timeout_s)
            raise SourceTimeout(f"{self.name}: next frame not due yet")
        if wait_ns > 0:
            time.sleep(wait_ns / NS)
        t_s = (due % self._span) / NS if self.loop else due / NS
        colour, depth = self.sensor.capture(t_s)
        arrival = time.monotonic_ns()
        device = None
        if self.has_device_clock:
            device = round(due * (1 + self.sim.options.kinect_drift_ppm * 1e-6)) + self.sim.device_offset_ns
        self._next += 1
        frames = [Frame(self.name, colour, arrival, device)]
        if depth is not None:
            frames.append(Frame(f"{self.name}_depth", depth, arrival, device))
        return frames

    def close(self) -> None:
        self._open = False

    def describe(self) -> str:
        cam = self.camera
        return f"{self.name}: simulated {cam.kind} camera {cam.width}x{cam.height} at {self.sim.options.fps:g} fps"


# --- replay of a recorded session -------------------------------------------------------------


class ReplaySource(Source):
    """One camera of a recorded SESSION, delivered at the pace it was recorded.

    Parameters
    ----------
    session
        An opened :class:`~recorder.session.Session`.
    camera
        Rig camera name; its colour stream and, where recorded, its depth stream are replayed.
    clock
        Shared start, so the cameras of one session keep their relative timing.
    loop
        Replay again from the start after the end (time keeps running).
    preload_s
        Decode this many seconds into memory first and replay (loop) them, so that decoding costs
        nothing during capture (for benchmarks of the recorder itself); ``None`` decodes as it goes.
    """

    def __init__(self, session: Any, camera: str, clock: SimClock, loop: bool = False, preload_s: float | None = None) -> None:
        self.session = session
        self.name = camera
        self.clock = clock
        self.loop = loop or preload_s is not None
        self.streams = [n for n, info in session.streams.items() if info.spec.camera == camera]
        if not self.streams:
            raise SourceError(session.path, f"no stream of camera {camera!r} to replay")
        self.colour = next(n for n in self.streams if session.streams[n].spec.kind == "colour")
        ts = session.timestamps(self.colour)
        self.has_device_clock = bool(ts.device_valid.all()) and len(ts) > 0
        self._n = session.frame_count(self.colour)
        if self._n == 0:
            raise SourceError(session.path, f"camera {camera!r} has no frames to replay")
        self._host = ts.host_time_ns[: self._n]
        self._device = ts.device_time_ns[: self._n]
        self._preloaded: dict[str, list[np.ndarray]] | None = None
        if preload_s is not None:
            first = self._host - self._host[0]
            self._n = max(1, int(np.searchsorted(first, preload_s * NS)))
        self._span = int(self._host[self._n - 1] - self._host[0]) + round(NS / session.streams[self.colour].spec.fps)
        self._iters: dict[str, Iterator[np.ndarray]] = {}
        self._k = 0
        self._preload = preload_s is not None

    def open(self) -> tuple[StreamSpec, ...]:
        counts = {n: self.session.frame_count(n) for n in self.streams}
        self._n = min([self._n, *counts.values()])
        if self._preloaded is not None:
            pass  # opened before: the frames are already in memory
        elif self._preload:
            self._preloaded = {n: list(self.session.frames(n, 0, self._n)) for n in self.streams}
        else:
            self._iters = {n: self.session.frames(n) for n in self.streams}
        return tuple(self.session.streams[n].spec for n in self.streams)

    def read(self, timeout_s: float) -> list[Frame]:
        if self._k >= self._n and not self.loop:
            raise SourceEnded(f"{self.name}: end of the replayed session")
        start = self.clock.start()
        lap, i = divmod(self._k, self._n)
        due = int(self._host[i] - self._host[0]) + lap * self._span
        wait_ns = due - (time.monotonic_ns() - start)
        if wait_ns > timeout_s * NS:
            time.sleep(timeout_s)
            raise SourceTimeout(f"{self.name}: next frame not due yet")
        if wait_ns > 0:
            time.sleep(wait_ns / NS)
        images = {}
        for name in self.streams:
            if self._preloaded is not None:
                images[name] = self._preloaded[name][i]
            else:
                if i == 0 and lap > 0:
                    self._iters[name] = self.session.frames(name)
                images[name] = next(self._iters[name])
        arrival = time.monotonic_ns()
        device = int(self._device[i]) + lap * self._span if self.has_device_clock else None
        self._k += 1
        return [Frame(name, images[name], arrival, device) for name in self.streams]

    def close(self) -> None:
        self._iters = {}
        self._preloaded = None

    def describe(self) -> str:
        spec = self.session.streams[self.colour].spec
        return f"{self.name}: replay of {self.session.path} ({', '.join(self.streams)}, {spec.width}x{spec.height} at {spec.fps:g} fps)"


# --- source specs on the command line ---------------------------------------------------------


def build_sources(
    spec: str,
    rig: Rig,
    fps: float = 30.0,
    sim_options: Any = None,
    procedure: Any = None,
    preload_s: float | None = None,
    loop: bool = False,
) -> tuple[list[Source], Rig]:
    """Sources from a ``--source`` text, and the rig the session will record with.

    ``sim`` (the whole simulated station, with its own rig); ``replay:PATH`` (every camera of a
    recorded SESSION, with its calibration); or a comma list of devices: ``kinect`` or
    ``kinect:ID``, ``webcam:N`` or ``webcam:N=CAMERA``. Devices map onto the rig's cameras in
    order: the Kinect onto the rig's RGB-D camera, webcams onto the colour cameras not yet taken.
    """
    spec = spec.strip()
    if spec == "sim":
        from recorder.sim.station import SimOptions, build_simulation

        sim = build_simulation(sim_options or SimOptions(scale=0.25), procedure)
        clock = SimClock()
        return [SimSource(sim, cam.name, clock, loop=loop) for cam in sim.rig], sim.rig
    if spec.startswith("replay:"):
        from recorder.session import open_session

        session = open_session(spec.split(":", 1)[1])
        clock = SimClock()
        cams = list(dict.fromkeys(info.spec.camera for info in session.streams.values()))
        return [ReplaySource(session, cam, clock, loop=loop, preload_s=preload_s) for cam in cams], session.rig()
    sources: list[Source] = []
    free = [cam.name for cam in rig if cam.kind == "rgb"]
    rgbd = [cam.name for cam in rig if cam.kind == "rgbd"]
    for item in (s.strip() for s in spec.split(",")):
        kind, _, arg = item.partition(":")
        name = ""
        if "=" in arg:
            arg, name = arg.split("=", 1)
        if kind == "kinect":
            if not name:
                if not rgbd:
                    raise SourceError(None, f"--source {item}: the rig has no RGB-D camera for the Kinect")
                name = rgbd.pop(0)
            cam = rig[name] if name in rig.names else None
            if cam is None:
                raise SourceError(None, f"--source {item}: camera {name!r} is not in the rig {rig.names}")
            res = next((k for k, wh in KINECT_COLOUR_RESOLUTIONS.items() if wh == (cam.width, cam.height)), None)
            if res is None:
                raise SourceError(None, f"--source {item}: the rig's {name} is {cam.width}x{cam.height}, not a Kinect colour resolution")
            sources.append(KinectSource(name, int(arg or 0), int(fps), resolution=res))
        elif kind == "webcam":
            if not arg.isdigit():
                raise SourceError(None, f"--source {item}: expected webcam:N with N the device index")
            if not name:
                if not free:
                    raise SourceError(None, f"--source {item}: the rig has no colour camera left for this webcam")
                name = free.pop(0)
            elif name in free:
                free.remove(name)
            if name not in rig.names:
                raise SourceError(None, f"--source {item}: camera {name!r} is not in the rig {rig.names}")
            cam = rig[name]
            sources.append(WebcamSource(name, int(arg), cam.width, cam.height, fps))
        else:
            raise SourceError(None, f"--source {item!r}: expected sim, replay:PATH, or devices kinect[:ID], webcam:N[=CAMERA]")
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        raise SourceError(None, f"--source {spec}: two devices feed the same camera ({names})")
    return sources, rig


__all__ = [
    "Frame",
    "KinectSource",
    "ReplaySource",
    "SimClock",
    "SimSource",
    "Source",
    "SourceEnded",
    "SourceError",
    "SourceFailed",
    "SourceTimeout",
    "WebcamSource",
    "build_sources",
]
