"""Camera streams as compact video for Rerun: H.264 in MP4 (``AssetVideo``), or JPEG frames.

A session's colour streams are Motion-JPEG segments, cheap to write at the station but large.
For review each stream is re-encoded once into an in-memory MP4 (libx264 from PyAV's wheel, no
B-frames so every decoder Rerun uses can follow it), which the recording embeds; the fallback is
JPEG-encoded frames at a decimated rate (``EncodedImage``).
"""

from __future__ import annotations

import io
from collections.abc import Iterable
from fractions import Fraction

import av
import cv2
import numpy as np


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
