"""Live view of a recording in Rerun: decimated camera views, prompts, faults and the live stage.

The recorder calls :class:`LiveView` as one of its observers. The view connects to a Rerun viewer
on loopback (``127.0.0.1:9876`` by default) or starts one: the native viewer where there is a
display, otherwise a headless server with the web viewer, both bound to ``127.0.0.1`` unless the
user asks for another address (``rr.spawn`` would listen on every interface, so it is not used).
Entity paths are those of the review recording (``world/cams/<cam>/image``, ``events``, ``stages/live``).
"""

from __future__ import annotations

import logging
import socket
import subprocess
import tempfile
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
import rerun as rr

from recorder.config import Procedure
from recorder.errors import AsmcheckError
from recorder.guidance import Trigger
from recorder.rig import Rig
from review import layout
from review.log import log_procedure, log_rig, log_world
from review.viewer import LOOPBACK, free_port, has_display, rerun_binary, stop_process, viewer_env, wait_listening

logger = logging.getLogger(__name__)

DEFAULT_PORT = 9876
LIVE_STAGE = "stages/live"


def _listening(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.3):
            return True
    except OSError:
        return False


@dataclass
class LiveViewer:
    """A viewer process started for the recording (``None`` process: an existing viewer was used)."""

    url: str
    process: subprocess.Popen | None = None
    web_url: str = ""
    log: IO[bytes] | None = None

    def stop(self) -> None:
        """Stop the viewer if it was started for the recording (an existing one is left alone)."""
        if self.process is not None:
            stop_process(self.process)
        if self.log is not None:
            self.log.close()


def start_viewer(bind: str = LOOPBACK, port: int = DEFAULT_PORT, web: bool | None = None, timeout_s: float = 60.0) -> LiveViewer:
    """Connect to a viewer listening on ``bind:port``, or start one there.

    ``web`` (default: when there is no display) starts a headless gRPC server with the web viewer
    instead of the native viewer; its URL is in :attr:`LiveViewer.web_url`.
    """
    host = LOOPBACK if bind in ("0.0.0.0", "::", LOOPBACK) else bind
    url = f"rerun+http://{host}:{port}/proxy"
    if _listening(host, port):
        logger.info("live view: using the Rerun viewer already on %s:%d", host, port)
        return LiveViewer(url)
    web = not has_display() if web is None else web
    cmd = [str(rerun_binary()), "--bind", bind, "--port", str(port)]
    web_url = ""
    if web:
        web_port = free_port(bind)
        cmd += ["--serve-web", "--web-viewer-port", str(web_port), "--server-memory-limit", "25%"]
        web_url = f"http://{host}:{web_port}/?url=rerun%2Bhttp%3A%2F%2F{host}%3A{port}%2Fproxy"
    log = tempfile.TemporaryFile()  # noqa: SIM115 - closed by LiveViewer.stop
    process = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=viewer_env())
    try:
        wait_listening(host, port, process, timeout_s)
    except AsmcheckError:
        process.kill()
        process.wait()
        log.close()
        raise
    logger.info("live view: started %s", " ".join(cmd))
    return LiveViewer(url, process, web_url, log)


class LiveView:
    """Recorder observer that streams the recording to Rerun.

    Parameters
    ----------
    rig, procedure
        Cameras and work areas, logged once (static).
    url
        gRPC URL of the viewer (see :func:`start_viewer`); ``None`` with ``save`` only.
    save
        Also (or only) write the live stream to this ``.rrd`` file.
    max_width
        Views are downscaled to at most this width and sent as JPEG.
    jpeg_quality
        JPEG quality of the views.
    """

    def __init__(
        self,
        rig: Rig,
        procedure: Procedure,
        url: str | None = None,
        save: Path | None = None,
        max_width: int = 640,
        jpeg_quality: int = 70,
    ) -> None:
        if url is None and save is None:
            raise ValueError("LiveView needs a viewer URL or a file to save to")
        self.rec = rr.RecordingStream(f"{layout.APPLICATION_ID}_live", recording_id=str(uuid.uuid4()))
        if url is not None and save is not None:
            self.rec.set_sinks(rr.GrpcSink(url), rr.FileSink(str(save)))
        elif url is not None:
            self.rec.connect_grpc(url)
        else:
            self.rec.save(str(save))
        self.rig = rig
        self.max_width = max_width
        self.jpeg_quality = jpeg_quality
        self._t0: int | None = None
        self._index = 0
        log_world(self.rec)
        log_rig(self.rec, rig)
        log_procedure(self.rec, procedure)
        self.rec.log(LIVE_STAGE, rr.SeriesLines(names="live stage"), static=True)

    def _time(self, host_time_ns: int) -> None:
        if self._t0 is None:
            self._t0 = host_time_ns
        self.rec.set_time(layout.TIME, duration=np.timedelta64(max(0, host_time_ns - self._t0), "ns"))

    def on_frame_set(self, host_time_ns: int, images: Mapping[str, np.ndarray]) -> Sequence[Trigger]:
        """Send the newest colour frame of every camera, downscaled, as JPEG."""
        self._time(host_time_ns)
        self.rec.set_time(layout.FRAME, sequence=self._index)
        self._index += 1
        for name, image in images.items():
            if image.ndim != 3 or name not in self.rig.names:
                continue
            f = min(1.0, self.max_width / image.shape[1])
            small = cv2.resize(image, None, fx=f, fy=f, interpolation=cv2.INTER_AREA) if f < 1.0 else image
            ok, jpeg = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if ok:
                self.rec.log(layout.image(name), rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
        return ()

    def on_event(self, record: Mapping[str, Any]) -> None:
        """Prompts, faults and live stages as a text log and the live stage series."""
        kind = str(record.get("kind", ""))
        self._time(int(record["host_time_ns"]))
        if kind == "live" and record.get("trigger") == "stage":
            self.rec.log(LIVE_STAGE, rr.Scalars(float(record["value"])))
        if kind in ("prompt", "fault", "fault_cleared", "start", "stop", "live", "calibration_capture"):
            text = str(record.get("text") or kind + "".join(f" {k}={v}" for k, v in record.items() if k not in ("kind", "host_time_ns")))
            level = "WARN" if kind == "fault" else "INFO"
            self.rec.log(layout.EVENTS, rr.TextLog(text, level=level))

    def close(self) -> None:
        """Flush what is still buffered."""
        self.rec.flush(timeout_sec=5.0)
        self.rec.disconnect()


__all__ = ["DEFAULT_PORT", "LiveView", "LiveViewer", "start_viewer"]
