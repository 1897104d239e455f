"""Camera streams as compact video for Rerun: H.264 in MP4 (``AssetVideo``), or JPEG frames.

A session's colour streams are Motion-JPEG segments, cheap to write at the station but large.
For review each stream is re-encoded once into an in-memory MP4 (libx264 from PyAV's wheel, no
B-frames so every decoder Rerun uses can follow it), which the recording embeds; the fallback is
JPEG-encoded frames at a decimated rate (``EncodedImage``). :func:`encode_view` is what a worker
process of the review runs for one stream.
"""

from __future__ import annotations

import io
import logging
from collections.abc import Callable, Iterable, Iterator
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from analysis.pipeline.frames import colour_frames, reduction_for
from recorder.session import Session, open_session
from recorder.video import DamagedSegment


def encode_h264(frames: Iterable[np.ndarray], fps: float, width: int, height: int, crf: int = 30, preset: str = "veryfast") -> bytes:
    """Encode BGR uint8 ``(H, W, 3)`` frames into an MP4 (H.264, constant frame rate ``fps``).

    Frame ``i`` has the presentation time ``i / fps`` seconds. Odd sizes are cropped by one pixel
    (yuv420p needs even dimensions).
    """
    w, h = width - width % 2, height - height % 2
    buf = io.BytesIO()
    with av.open(buf, "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=Fraction(round(fps * 1000), 1000))
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.codec_context.options = {"crf": str(crf), "preset": preset, "bf": "0"}
        for i, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image[:h, :w]), format="bgr24")
            frame.pts = i
            frame.time_base = Fraction(1000, round(fps * 1000))
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return buf.getvalue()


def encode_jpeg(image: np.ndarray, quality: int = 80) -> bytes:
    """One BGR uint8 frame as JPEG bytes."""
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return data.tobytes()


def every_frame(
    session: Session, name: str, on_damage: Callable[[DamagedSegment], None], start: int = 0, stop: int | None = None, reduction: int = 1
) -> Iterator[np.ndarray]:
    """Frames ``start .. stop-1`` of a stream at ``1 / reduction`` size (:func:`~analysis.pipeline.frames.colour_frames`), a
    black frame for each one a damaged segment lost (the video keeps one frame per camera frame)."""
    spec = session.streams[name].spec
    stop = session.frame_count(name) if stop is None else stop
    black = np.zeros((-(-spec.height // reduction), -(-spec.width // reduction), 3), np.uint8)
    index = start
    for i, image in colour_frames(session, name, np.arange(start, stop), reduction, on_damage):
        for _ in range(index, i):
            yield black
        yield image
        index = i + 1
    for _ in range(index, stop):
        yield black


def encode_view(session_path: Path, name: str, width: int, crf: int) -> tuple[bytes, list[DamagedSegment]]:
    """One colour stream as an H.264 MP4 at the review size (a worker process): every frame at the
    smallest JPEG reduced size still ``width`` wide (:func:`~analysis.pipeline.frames.reduction_for`),
    and the damaged segments read past (logged by the parent, which has the logging set up). It lives
    here, apart from the recording's builder, so that a worker process imports only the decoder and
    the encoder (not Rerun and the analysis steps)."""
    logging.disable(logging.WARNING)  # this worker process's warnings: the damaged segments, returned
    session = open_session(session_path)
    spec = session.streams[name].spec
    r = reduction_for(spec.width, width)
    damaged: list[DamagedSegment] = []
    mp4 = encode_h264(every_frame(session, name, damaged.append, reduction=r), spec.fps, -(-spec.width // r), -(-spec.height // r), crf=crf)
    return mp4, damaged
