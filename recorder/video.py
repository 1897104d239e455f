"""Crash-safe video streams: each stream is a series of numbered Matroska segments.

A segment holds ``segment_frames`` frames (default one second). While it is being written it is
called ``<stem>-NNNNNN.mkv.part``; when full it is closed, fsynced and renamed to
``<stem>-NNNNNN.mkv``. A writer killed at any moment therefore leaves every closed segment intact,
and the open ``.part`` segment readable up to what reached the disk. Colour is Motion-JPEG
(intra-only, every frame decodable on its own; a camera's JPEG pictures are written as they came,
as packets, without a decode and encode) or H.264; depth is FFV1
``gray16le``, lossless and exact for uint16 millimetres. Reading a stream back across its segments
(:func:`read_stream`) reports a segment damaged later (it does not decode, or ends early) with the
frames it holds and those lost (:class:`DamagedSegment`), and goes on at the next one.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np

from recorder.jpeg import NotJpeg, jpeg_size

logger = logging.getLogger(__name__)

COLOUR_CODECS = ("mjpeg", "h264")
DEPTH_CODECS = ("ffv1",)
INTRA_CODECS = ("mjpeg", "ffv1")  # every packet one frame that decodes on its own
_PIX_FMT = {"mjpeg": "yuvj420p", "h264": "yuv420p", "ffv1": "gray16le"}
_FF_QP2LAMBDA = 118


def segment_name(stem: str, index: int) -> str:
    """File name of segment ``index`` of the stream with file stem ``stem``."""
    return f"{stem}-{index:06d}.mkv"


def fsync_path(path: Path) -> None:
    """fsync a file or directory by path (best effort on filesystems that refuse directories)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as exc:  # some filesystems refuse fsync on a directory; the data files were synced
        logger.debug("fsync(%s) refused: %s", path, exc)
    finally:
        os.close(fd)


@dataclass(frozen=True)
class VideoFormat:
    """What a stream holds: size, nominal rate and codec.

    Attributes
    ----------
    width, height
        Pixels.
    fps
        Nominal frames per second (the container time base; true times are in the timestamp table).
    codec
        ``"mjpeg"`` or ``"h264"`` for colour (BGR uint8 ``(H, W, 3)``), ``"ffv1"`` for depth
        (uint16 ``(H, W)``).
    quality
        MJPEG quantiser (2 best .. 31 worst) or H.264 CRF; ignored by FFV1, which is lossless.
    """

    width: int
    height: int
    fps: float
    codec: str
    quality: int = 3

    @property
    def is_depth(self) -> bool:
        """True for 16-bit depth streams."""
        return self.codec in DEPTH_CODECS

    @property
    def frame_shape(self) -> tuple[int, ...]:
        """Shape of one frame as an array."""
        return (self.height, self.width) if self.is_depth else (self.height, self.width, 3)

    @property
    def frame_dtype(self) -> type:
        """dtype of one frame as an array."""
        return np.uint16 if self.is_depth else np.uint8


class SegmentedVideoWriter:
    """Write frames of one stream into numbered, crash-safe Matroska segments.

    Parameters
    ----------
    folder
        Directory for the segment files.
    stem
        File stem, e.g. ``"kinect"`` gives ``kinect-000000.mkv``, ...
    fmt
        Size, rate and codec.
    segment_frames
        Frames per segment. A segment is closed and fsynced when full; a crash leaves the open
        one (``.part``) readable up to the frame before the newest, which the muxer still holds.
        Up to a segment of frames may still be in the OS's cache, not on the disk, when the power fails.
    """

    def __init__(self, folder: Path, stem: str, fmt: VideoFormat, segment_frames: int) -> None:
        if segment_frames < 1:
            raise ValueError(f"segment_frames must be >= 1, got {segment_frames}")
        if fmt.codec not in COLOUR_CODECS + DEPTH_CODECS:
            raise ValueError(f"unknown codec {fmt.codec!r}; expected one of {COLOUR_CODECS + DEPTH_CODECS}")
        self.folder = Path(folder)
        self.stem = stem
        self.fmt = fmt
        self.segment_frames = segment_frames
        self.frames_written = 0
        self.segments_closed = 0
        self._container: av.container.OutputContainer | None = None
        self._stream: av.video.stream.VideoStream | None = None
        self._part: Path | None = None
        self._encoded = False  # frames of the open segment went through the encoder (else JPEG packets)

    def _open_segment(self) -> None:
        index = self.frames_written // self.segment_frames
        self._part = self.folder / (segment_name(self.stem, index) + ".part")
        # A killed writer leaves the open segment readable up to the frame before its last one. Matroska
        # keeps its open cluster in memory and writes it out when a packet starts the next cluster:
        # cluster_size_limit 0 starts one at every packet (by default only at a keyframe once the
        # cluster holds 4 KiB, so small frames or H.264's inter frames piled up in memory), and
        # flush_packets sends each written cluster to the file at once.
        self._container = av.open(str(self._part), mode="w", format="matroska", container_options={"flush_packets": "1", "cluster_size_limit": "0"})
        rate = round(self.fmt.fps) if float(self.fmt.fps).is_integer() else self.fmt.fps
        stream = self._container.add_stream(self.fmt.codec, rate=rate)
        stream.width = self.fmt.width
        stream.height = self.fmt.height
        stream.pix_fmt = _PIX_FMT[self.fmt.codec]
        cc = stream.codec_context
        if self.fmt.codec == "mjpeg":
            cc.qscale = True
            cc.global_quality = self.fmt.quality * _FF_QP2LAMBDA
        elif self.fmt.codec == "h264":
            # zerolatency: no lookahead or B-frames, so each frame's packet leaves the encoder with it (else
            # about a dozen frames wait in x264 and a crash loses them)
            cc.options = {"crf": str(self.fmt.quality), "preset": "veryfast", "tune": "zerolatency", "g": str(self.segment_frames)}
        elif self.fmt.codec == "ffv1":
            cc.options = {"level": "3", "g": "1", "slicecrc": "1"}
        self._stream = stream
        self._time_base = Fraction(1, rate) if isinstance(rate, int) else Fraction(1 / rate).limit_denominator(1_000_000)
        self._encoded = False

    def _close_segment(self) -> None:
        assert self._container is not None and self._stream is not None and self._part is not None
        if self._encoded:
            for packet in self._stream.encode():
                self._container.mux(packet)
        self._container.close()
        fsync_path(self._part)
        final = self._part.with_suffix("")  # drop ".part"
        self._part.replace(final)
        fsync_path(self.folder)
        self.segments_closed += 1
        self._container = self._stream = self._part = None

    def write(self, image: np.ndarray | bytes) -> None:
        """Append one frame: BGR uint8 ``(H, W, 3)`` for colour, uint16 ``(H, W)`` mm for depth, or
        one JPEG picture (``bytes``, as a camera delivers it) for an MJPEG stream, muxed as it is."""
        if isinstance(image, bytes):
            self._write_jpeg(image)
            return
        if image.shape != self.fmt.frame_shape or image.dtype != self.fmt.frame_dtype:
            raise ValueError(
                f"{self.stem}: expected a {np.dtype(self.fmt.frame_dtype).name} frame of shape {self.fmt.frame_shape}, got {image.dtype.name} {image.shape}"
            )
        if self._container is None:
            self._open_segment()
        assert self._container is not None and self._stream is not None
        self._encoded = True
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="gray16le" if self.fmt.is_depth else "bgr24")
        frame.pts = self.frames_written % self.segment_frames
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames_written += 1
        if self.frames_written % self.segment_frames == 0:
            self._close_segment()

    def _write_jpeg(self, data: bytes) -> None:
        if self.fmt.codec != "mjpeg":
            raise ValueError(f"{self.stem}: a JPEG picture goes only into an MJPEG stream, this one is {self.fmt.codec}")
        try:
            size = jpeg_size(data)
        except NotJpeg as exc:
            raise ValueError(f"{self.stem}: {exc}") from None
        if size != (self.fmt.width, self.fmt.height):
            raise ValueError(f"{self.stem}: expected a {self.fmt.width}x{self.fmt.height} picture, got {size[0]}x{size[1]}")
        if self._container is None:
            self._open_segment()
        assert self._container is not None and self._stream is not None
        index = self.frames_written % self.segment_frames
        packet = av.Packet(data)
        packet.stream = self._stream
        packet.pts = packet.dts = index
        packet.time_base = self._time_base
        packet.is_keyframe = True
        self._container.mux(packet)
        self.frames_written += 1
        if self.frames_written % self.segment_frames == 0:
            self._close_segment()

    @property
    def at_segment_boundary(self) -> bool:
        """True when every frame written so far is in a closed, fsynced segment."""
        return self._container is None

    def close(self) -> None:
        """Close the open segment, if any."""
        if self._container is not None:
            self._close_segment()


#: what decoding a damaged segment raises: FFmpeg's container and codec errors, and EOF inside a packet
DECODE_ERRORS = (av.error.FFmpegError, EOFError)


def decode_segment(path: Path, fmt: VideoFormat, skip: int = 0, tolerant: bool = False, only: frozenset[int] | None = None) -> Iterator[np.ndarray]:
    """Decode the frames of one segment file, skipping the first ``skip``.

    With ``only`` (positions within the segment; the intra-only codecs MJPEG and FFV1, whose every
    packet is one frame that decodes on its own) just those packets are decoded, the others only
    read from the file. With ``tolerant``, decoding stops quietly at the first damaged or truncated
    packet (for the ``.part`` segment a crashed writer left); otherwise such an error (one of
    :data:`DECODE_ERRORS`) propagates, for :func:`read_stream`, which knows the frames the segment
    holds, to report. A truncated file may also just end early, without an error.
    """
    if only is not None and fmt.codec not in INTRA_CODECS:
        raise ValueError(f"{path}: frames can be picked only from intra-only codecs {INTRA_CODECS}, not {fmt.codec!r}")
    try:
        container = av.open(str(path), mode="r")
    except av.error.FFmpegError:
        if tolerant:
            return
        raise
    pix = "gray16le" if fmt.is_depth else "bgr24"
    with container:
        try:
            if only is None:
                for i, frame in enumerate(container.decode(video=0)):
                    if i >= skip:
                        yield frame.to_ndarray(format=pix)
                return
            last = max(only, default=-1)
            for i, packet in enumerate(container.demux(video=0)):
                if i > last or packet.size == 0:
                    break
                if i in only:
                    for frame in packet.decode():
                        yield frame.to_ndarray(format=pix)
        except DECODE_ERRORS:
            if not tolerant:
                raise
            logger.debug("stopped at a damaged packet in %s", path)


def decode_error_text(exc: BaseException) -> str:
    """What a decoding error says, without the file name FFmpeg appends (the caller names the file)."""
    if isinstance(exc, av.error.FFmpegError) and exc.strerror:
        return exc.strerror
    return str(exc) or type(exc).__name__


def count_decodable_frames(path: Path, fmt: VideoFormat) -> int:
    """Number of frames of a (possibly truncated) segment that decode."""
    return sum(1 for _ in decode_segment(path, fmt, tolerant=True))


@dataclass(frozen=True)
class DamagedSegment:
    """A segment file that did not decode to the end of the frames asked of it (:func:`read_stream`).

    Attributes
    ----------
    stream
        The stream's name.
    path
        The segment file.
    holds
        ``(first, last)``: the frame indices of the stream the segment holds (inclusive).
    lost
        ``(first, last)``: the frames a read asked for and did not get (inclusive, within ``holds``).
    reason
        What the decoder said, or that the file ended early (truncated).
    """

    stream: str
    path: Path
    holds: tuple[int, int]
    lost: tuple[int, int]
    reason: str

    @property
    def problem(self) -> str:
        """One line without the path: the reason and the frames lost."""
        lost = f"frames {self.lost[0]}..{self.lost[1]} of stream {self.stream!r} unreadable"
        if self.lost != self.holds:
            lost += f" (the segment holds frames {self.holds[0]}..{self.holds[1]})"
        return f"damaged segment ({self.reason}): {lost}"

    @property
    def message(self) -> str:
        """``<path>: <problem>``."""
        return f"{self.path}: {self.problem}"

    def to_json(self, root: Path) -> dict[str, Any]:
        """A JSON record, the file relative to ``root`` (the session folder)."""
        return {"stream": self.stream, "file": str(self.path.relative_to(root)), "holds": list(self.holds), "lost": list(self.lost), "reason": self.reason}


def read_stream(
    folder: Path, stem: str, fmt: VideoFormat, segment_frames: int, n_frames: int, start: int, stop: int, on_damage: Callable[[DamagedSegment], None]
) -> Iterator[tuple[int, np.ndarray]]:
    """``(index, image)`` for frames ``start .. stop-1`` (in order) of a stream of ``n_frames`` in ``folder``.

    Segment ``k`` holds frames ``k * segment_frames ..``; where the closed segment is absent, its
    ``.part`` is read, tolerantly (an unfinished recording, its frames counted already). A segment
    that does not decode up to the frames asked of it (an error, or the file ends early) is passed
    to ``on_damage`` with the frames it holds and those lost; reading goes on at the next segment.
    """
    index = start
    while index < stop:
        k = index // segment_frames
        holds = (k * segment_frames, min(n_frames, (k + 1) * segment_frames) - 1)
        end = min(stop, holds[1] + 1)
        path = folder / segment_name(stem, k)
        tolerant = not path.exists()
        if tolerant:
            path = path.with_name(path.name + ".part")
        reason = "the file ends early"
        try:
            for image in decode_segment(path, fmt, skip=index - holds[0], tolerant=tolerant):
                yield index, image
                index += 1
                if index >= end:
                    break
        except DECODE_ERRORS as exc:
            reason = decode_error_text(exc)
        if index < end:
            on_damage(DamagedSegment(stem, path, holds, (index, end - 1), reason))
            index = end


def read_stream_at(
    folder: Path, stem: str, fmt: VideoFormat, segment_frames: int, n_frames: int, indices: Iterable[int], on_damage: Callable[[DamagedSegment], None]
) -> Iterator[tuple[int, np.ndarray]]:
    """``(index, image)`` for just the frames ``indices`` (in increasing order) of an intra-only stream.

    Like :func:`read_stream`, but only the asked frames are decoded (the segments without any are
    not opened): the depth of the frame sets where a hand is, say. A segment that does not yield
    every frame asked of it is passed to ``on_damage`` (``lost`` spans the frames it did not give).
    """
    wanted = sorted({int(i) for i in indices if 0 <= int(i) < n_frames})
    by_segment: dict[int, list[int]] = {}
    for i in wanted:
        by_segment.setdefault(i // segment_frames, []).append(i)
    for k, want in by_segment.items():
        first = k * segment_frames
        holds = (first, min(n_frames, first + segment_frames) - 1)
        path = folder / segment_name(stem, k)
        tolerant = not path.exists()
        if tolerant:
            path = path.with_name(path.name + ".part")
        got = 0
        reason = "the file ends early"
        try:
            for image in decode_segment(path, fmt, tolerant=tolerant, only=frozenset(i - first for i in want)):
                yield want[got], image
                got += 1
        except DECODE_ERRORS as exc:
            reason = decode_error_text(exc)
        if got < len(want):
            on_damage(DamagedSegment(stem, path, holds, (want[got], want[-1]), reason))


def read_packets(folder: Path, stem: str, segment_frames: int, n_frames: int, start: int, stop: int) -> Iterator[bytes]:
    """The stored packets of frames ``start .. stop-1`` of an intra-only stream, undecoded: for an
    MJPEG stream, each frame's JPEG picture as the camera delivered it (a replay delivers these).

    Raises
    ------
    FFmpegError
        (one of :data:`DECODE_ERRORS`) where a segment cannot be read; ``EOFError`` where it holds
        fewer packets than the timestamp table says.
    """
    index = start
    while index < stop:
        k = index // segment_frames
        path = folder / segment_name(stem, k)
        if not path.exists():
            path = path.with_name(path.name + ".part")
        end = min(stop, (k + 1) * segment_frames, n_frames)
        with av.open(str(path), mode="r") as container:
            for i, packet in enumerate(container.demux(video=0)):
                if packet.size == 0 or index >= end:
                    break
                if i == index - k * segment_frames:
                    yield bytes(packet)
                    index += 1
        if index < end:
            raise EOFError(f"{path}: holds fewer packets than frames {index}..{end - 1}")
