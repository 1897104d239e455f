"""Record a SESSION from live sources: one capture thread per device, one writer thread per stream.

::

    source thread --(stamp, clock map, interval watch)--> bounded queue --> writer thread --> SESSION
           \\--> latest frame per stream --> main loop: observers (live view, live analysis,
                                                         calibration capture), guidance, disk, watchdog

A full queue drops the frame (counted per stream) instead of stalling the capture; a slow disk
therefore costs frames, never the other streams. The session is written per the SESSION contract
(``recorder.session``): a SIGKILL loses at most what sat in the queues (``queue_s``) and the last
two frames of a stream (Matroska's muxer holds the newest packet back until the next one). A
source that fails mid-session is reported, its gap recorded, and the other streams go on; a
source missing at start is an error before anything is written.

The options are :mod:`recorder.record_options`, the writer thread :mod:`recorder.stream_writer`,
the operator's keys at a terminal :mod:`recorder.terminal_keys`.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import shutil
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from recorder.clock import ClockAligner, IntervalMonitor
from recorder.config import Procedure
from recorder.guidance import Guide, Trigger
from recorder.guided_labels import write_derived_labels
from recorder.jpeg import NotJpeg, decode_jpeg
from recorder.record_options import RecorderError, RecordOptions
from recorder.rig import Rig
from recorder.session import StreamSpec, depth_camera, ensure_new_session_dir
from recorder.session_writer import SessionWriter
from recorder.sources.base import Frame, Source, SourceEnded, SourceError, SourceFailed, SourceTimeout
from recorder.stream_writer import StreamWriterThread

logger = logging.getLogger(__name__)

NS = 1_000_000_000
MB = 1_000_000


class Observer(Protocol):
    """Something that watches the recording live (viewer, live analysis, calibration capture)."""

    def on_frame_set(self, host_time_ns: int, images: Mapping[str, np.ndarray]) -> Sequence[Trigger]:
        """The newest frame of every stream (called from the main loop at ``tap_fps``); may return triggers."""
        ...

    def on_event(self, record: Mapping[str, Any]) -> None:
        """Every event written to ``events.jsonl``."""
        ...

    def close(self) -> None:
        """The recording ended."""
        ...


def estimated_bytes_per_s(specs: Sequence[StreamSpec]) -> float:
    """A generous estimate of the disk rate of some streams (MJPEG ~0.25 B/px, H.264 ~0.15 B/px at the default
    quality, as the recorder encodes it without lookahead: 0.148 on simulated frames; FFV1 depth ~0.6 B/px)."""
    per_px = {"mjpeg": 0.25, "h264": 0.15, "ffv1": 0.6}
    return float(sum(s.width * s.height * per_px[s.codec] * s.fps for s in specs))


@dataclass
class StreamStats:
    """Live figures of one stream."""

    spec: StreamSpec
    monitor: IntervalMonitor
    queue_high_water: int = 0
    last_host_ns: int | None = None
    failed: str | None = None
    seen: int = 0
    gap_events: int = 0


class Recorder:
    """Record one SESSION from live sources.

    Parameters
    ----------
    path
        The new SESSION folder (must not exist or be empty).
    sources
        The devices; each delivers streams of a rig camera.
    rig, procedure
        Stored in the session; every stream's size must match its rig camera.
    options
        See :class:`RecordOptions`.
    guide
        Prompt the operator (``None``: unattended, no prompts).
    observers
        Live watchers; their triggers move the guidance on.
    on_event
        Called with every event record (the CLI prints prompts and faults).
    disk_usage
        ``shutil.disk_usage``-like function (tests simulate a filling disk with it).
    """

    def __init__(
        self,
        path: str | Path,
        sources: Sequence[Source],
        rig: Rig,
        procedure: Procedure,
        options: RecordOptions,
        guide: bool = True,
        observers: Sequence[Observer] = (),
        on_event: Callable[[Mapping[str, Any]], None] | None = None,
        disk_usage: Callable[[str | Path], Any] = shutil.disk_usage,
    ) -> None:
        if not sources:
            raise RecorderError(None, "no sources to record")
        self.path = Path(path)
        self.sources = list(sources)
        self.rig = rig
        self.procedure = procedure
        self.options = options
        self.observers = list(observers)
        self.on_event = on_event
        self.disk_usage = disk_usage
        self.guide = Guide(procedure, self._say) if guide else None
        self.commands: queue.Queue[str] = queue.Queue()
        self.stop_event = threading.Event()
        self.stop_reason = ""
        self._session: SessionWriter | None = None
        self._writers: dict[str, StreamWriterThread] = {}
        self._stats: dict[str, StreamStats] = {}
        self._latest: dict[str, tuple[int, np.ndarray | bytes]] = {}
        self._aligners: dict[str, ClockAligner] = {}
        self._source_alive: dict[str, bool] = {}
        self._last_arrival: dict[str, int] = {}
        self._stalled: set[str] = set()
        self._fatal: str | None = None
        self._lock = threading.Lock()
        self._every = {k: int(v) for k, v in options.every.items()}

    # --- events ---------------------------------------------------------------------------

    def event(self, kind: str, host_time_ns: int | None = None, **data: Any) -> None:
        """Log an event to the session, the observers and the caller."""
        t = time.monotonic_ns() if host_time_ns is None else int(host_time_ns)
        if self._session is not None:
            self._session.event(kind, host_time_ns=t, **data)
        record = {"host_time_ns": t, "kind": kind, **data}
        for obs in self.observers:
            obs.on_event(record)
        if self.on_event is not None:
            self.on_event(record)

    def _say(self, text: str, data: Mapping[str, Any]) -> None:
        self.event("prompt", text=text, **data)

    def stop(self, reason: str) -> None:
        """Ask the recording to stop (thread- and signal-safe)."""
        if not self.stop_reason:
            self.stop_reason = reason
        self.stop_event.set()

    # --- set-up ---------------------------------------------------------------------------

    def _check_disk(self, specs: Sequence[StreamSpec]) -> None:
        folder = self.path if self.path.exists() else self.path.parent
        while not folder.exists():
            folder = folder.parent
        free = self.disk_usage(folder).free
        rate = estimated_bytes_per_s(specs)
        seconds = self.options.duration_s if self.options.duration_s is not None else 60.0
        need = self.options.min_free_mb * MB + rate * seconds
        if free < need:
            raise RecorderError(
                folder,
                f"only {free / MB:.0f} MB free; recording {seconds:g} s needs about {rate * seconds / MB:.0f} MB "
                f"plus the {self.options.min_free_mb:g} MB reserve",
            )

    def _open_sources(self) -> list[StreamSpec]:
        specs: list[StreamSpec] = []
        opened: list[Source] = []
        try:
            for source in self.sources:
                got = source.open()
                opened.append(source)
                for spec in got:
                    if spec.camera not in self.rig.names:
                        raise SourceError(None, f"source {source.name}: camera {spec.camera!r} is not in the rig {self.rig.names}")
                    self._take_depth_camera(source, spec.camera)
                    try:
                        cam = depth_camera(self.rig, spec) if spec.kind == "depth" else self.rig[spec.camera]
                    except ValueError as exc:
                        raise SourceError(None, f"source {source.name}: {exc}") from None
                    if (cam.width, cam.height) != (spec.width, spec.height):
                        raise SourceError(
                            None, f"source {source.name}: stream {spec.name} is {spec.width}x{spec.height}, the rig's {cam.name} is {cam.width}x{cam.height}"
                        )
                specs.extend(self._as_recorded(spec) for spec in got)
        except BaseException:
            for source in opened:
                source.close()
            raise
        return specs

    def _take_depth_camera(self, source: Source, camera: str) -> None:
        """Store the depth camera the device knows (e.g. the Kinect's factory calibration for its depth mode) in the rig."""
        known = source.depth_camera(self.rig[camera])
        if known is not None:
            self.rig = Rig(tuple(known if c.name == camera else c for c in self.rig), self.rig.world_camera, self.rig.source, self.rig.metadata)

    def _as_recorded(self, spec: StreamSpec) -> StreamSpec:
        step = int(self.options.every.get(spec.name, 1))
        quality = self.options.colour_quality if spec.kind == "colour" and spec.codec == "mjpeg" else spec.quality
        return dataclasses.replace(spec, fps=spec.fps / step, quality=quality)

    # --- threads --------------------------------------------------------------------------

    def _writer_error(self, stream: str, exc: BaseException) -> None:
        with self._lock:
            if self._fatal is None:
                self._fatal = f"writing {stream} failed: {exc}"
        self.stop("write error")

    def _capture(self, source: Source) -> None:
        aligner = self._aligners.get(source.name)
        try:
            while not self.stop_event.is_set():
                try:
                    frames = source.read(self.options.read_timeout_s)
                except SourceTimeout:
                    continue
                self._deliver(source, frames, aligner)
        except SourceEnded as exc:
            self._source_alive[source.name] = False
            self.event("source_end", source=source.name, text=str(exc))
            if not any(self._source_alive.values()):
                self.stop("end of the sources")
        except SourceFailed as exc:
            self._source_failed(source, str(exc))
        except Exception as exc:
            logger.exception("source %s failed", source.name)
            self._source_failed(source, f"{type(exc).__name__}: {exc}")

    def _deliver(self, source: Source, frames: list[Frame], aligner: ClockAligner | None) -> None:
        if not frames:
            return
        arrival = frames[0].arrival_ns
        self._last_arrival[source.name] = arrival
        if source.name in self._stalled:
            self._stalled.discard(source.name)
            self.event("fault_cleared", source=source.name, text=f"{source.name} delivers again")
        mapped = None
        if aligner is not None and frames[0].device_time_ns is not None:
            mapped = aligner.add(frames[0].device_time_ns, arrival)
        for frame in frames:
            stats = self._stats[frame.stream]
            stats.seen += 1
            step = self._every.get(frame.stream, 1)
            if step > 1 and (stats.seen - 1) % step:
                continue
            host = frame.arrival_ns
            if aligner is not None and frame.device_time_ns is not None and aligner.fit is not None:
                host = mapped if frame is frames[0] else min(int(aligner.fit.to_host(frame.device_time_ns)), frame.arrival_ns)
            if stats.last_host_ns is not None and host <= stats.last_host_ns:
                host = stats.last_host_ns + 1
            stats.last_host_ns = host
            missed = stats.monitor.observe(frame.device_time_ns if frame.device_time_ns is not None else host)
            if (missed >= 2 or (missed and stats.monitor.device_clock)) and stats.gap_events < 100:
                stats.gap_events += 1
                self.event("gap", host_time_ns=host, stream=frame.stream, missed=missed)
            writer = self._writers[frame.stream]
            if writer.put(frame.image, host, frame.device_time_ns):
                stats.queue_high_water = max(stats.queue_high_water, writer.queue.qsize())
            elif self._session is not None:
                self._session.record_drop(frame.stream)
            self._latest[frame.stream] = (host, frame.image)

    def _source_failed(self, source: Source, reason: str) -> None:
        self._source_alive[source.name] = False
        now = time.monotonic_ns()
        for stats in self._stats.values():
            if stats.spec.camera == source.name and stats.failed is None:
                stats.failed = reason
        if self.stop_event.is_set():
            return
        self.event("fault", host_time_ns=now, source=source.name, text=f"{source.name} stopped: {reason}; the other streams go on")
        if not any(self._source_alive.values()):
            self.stop("every source stopped")

    # --- the loop -------------------------------------------------------------------------

    def _frame_set(self) -> tuple[int, dict[str, np.ndarray]] | None:
        """The newest frame of every stream, for the observers: a JPEG picture is decoded only here (at ``tap_fps``)."""
        latest = dict(self._latest)
        if not latest:
            return None
        host = max(t for t, _ in latest.values())
        images = {}
        for name, (_, image) in latest.items():
            try:
                images[name] = decode_jpeg(image) if isinstance(image, bytes) else image
            except NotJpeg:
                logger.debug("%s: the newest picture does not decode; left out of the live frame set", name)
        return host, images

    def _watch(self, now: int) -> None:
        for source in self.sources:
            if not self._source_alive.get(source.name) or source.name in self._stalled:
                continue
            last = self._last_arrival.get(source.name, self._started_ns)
            if now - last > self.options.stall_s * NS:
                self._stalled.add(source.name)
                self.event("fault", host_time_ns=now, source=source.name, text=f"{source.name} has delivered nothing for {(now - last) / NS:.1f} s")

    def _wait_for_start(self) -> bool:
        if self.on_event is not None:
            self.on_event({"host_time_ns": time.monotonic_ns(), "kind": "ready", "text": "Cameras ready. Press Enter to start recording (q + Enter: quit)."})
        while not self.stop_event.is_set():
            try:
                command = self.commands.get(timeout=0.1)
            except queue.Empty:
                continue
            if command == "next":
                return True
            if command == "stop":
                self.stop("stopped before the start")
        return False

    def run(self) -> Path | None:
        """Record until the duration, a stop (key, signal, assembly complete) or a fault; return the
        session path (``None``: stopped before the start key, nothing written)."""
        ensure_new_session_dir(self.path)
        specs = self._open_sources()
        try:
            self._check_disk(specs)
            started = self._wait_for_start() if self.options.wait_for_start else True
        except BaseException:
            for source in self.sources:
                source.close()
            raise
        if not started:
            for source in self.sources:
                source.close()
            return None
        session = SessionWriter.create(
            self.path, self.rig, self.procedure, specs, station=self.options.station, segment_s=self.options.segment_s, mode=self.options.mode
        )
        self._session = session
        status = "complete"
        captures: list[threading.Thread] = []
        try:
            for source in self.sources:
                for relative, data in source.device_files().items():
                    session.add_file(relative, data)
                if source.has_device_clock:
                    self._aligners[source.name] = ClockAligner()
                self._source_alive[source.name] = True
            for spec in specs:
                device = next(s for s in self.sources if s.name == spec.camera).has_device_clock
                self._stats[spec.name] = StreamStats(spec, IntervalMonitor(spec.period_ns, device_clock=device))
                w = StreamWriterThread(session, spec.name, max(2, round(self.options.queue_s * spec.fps)), self._writer_error)
                self._writers[spec.name] = w
                w.start()
            self._started_ns = time.monotonic_ns()
            self.event("start", sources=[s.describe() for s in self.sources], duration_s=self.options.duration_s)
            for source in self.sources:
                th = threading.Thread(target=self._capture, args=(source,), name=f"capture-{source.name}", daemon=True)
                th.start()
                captures.append(th)
            if self.guide is not None:
                self.guide.begin()
            status = self._loop()
        except BaseException:
            status = "aborted"
            self.stop("error")
            raise
        finally:
            self._finish(session, captures, status)
        return self.path

    def _loop(self) -> str:
        opts = self.options
        tick = 1.0 / opts.tap_fps
        next_disk = time.monotonic()
        completed_at: float | None = None
        while not self.stop_event.wait(tick):
            now = time.monotonic()
            if opts.duration_s is not None and now - self._started_ns / NS >= opts.duration_s:
                self.stop("duration reached")
                break
            while True:
                try:
                    command = self.commands.get_nowait()
                except queue.Empty:
                    break
                if command == "stop":
                    self.stop("stopped by the operator")
                elif command == "next" and self.guide is not None:
                    self.guide.handle(Trigger("key"))
            if self.stop_event.is_set():
                break
            frame_set = self._frame_set()
            if frame_set is not None:
                for obs in self.observers:
                    for trigger in obs.on_frame_set(*frame_set):
                        self.event("live", trigger=trigger.kind, value=trigger.value)
                        if self.guide is not None:
                            self.guide.handle(trigger)
            if self.guide is not None and self.guide.done and opts.stop_when_complete:
                completed_at = completed_at or now
                if now - completed_at >= opts.stop_delay_s:
                    self.stop("assembly complete")
                    break
            if now >= next_disk:
                next_disk = now + opts.disk_check_s
                free = self.disk_usage(self.path).free
                if free < opts.min_free_mb * MB:
                    self.event("fault", text=f"disk almost full: {free / MB:.0f} MB left (reserve {opts.min_free_mb:g} MB); recording stopped")
                    self.stop("disk low")
                    break
            self._watch(time.monotonic_ns())
        reason = self.stop_reason
        return "aborted" if reason in ("disk low", "write error", "every source stopped", "error") else "complete"

    def _finish(self, session: SessionWriter, captures: list[threading.Thread], status: str) -> None:
        self.stop_event.set()
        for th in captures:
            th.join(timeout=self.options.read_timeout_s + 2.0)
        for th, source in zip(captures, self.sources):
            if th.is_alive():
                self._source_failed(source, "did not stop (blocked in the driver)")
        for writer in self._writers.values():
            writer.finish()
        for writer in self._writers.values():
            writer.join()
        for source in self.sources:
            try:
                source.close()
            except Exception as exc:
                logger.warning("closing %s failed: %s", source.name, exc)
        for obs in self.observers:
            obs.close()
        failed = []
        for name, stats in self._stats.items():
            extra: dict[str, Any] = {
                "frames_missed": stats.monitor.missed,
                "late_frames": stats.monitor.late,
                "gaps": stats.monitor.gaps,
                "queue_high_water": stats.queue_high_water,
                "queue_size": self._writers[name].queue.maxsize,
            }
            aligner = self._aligners.get(stats.spec.camera)
            if aligner is not None:
                extra["clock"] = aligner.summary()
            if stats.failed is not None:
                extra["failed"] = stats.failed
                failed.append({"stream": name, "reason": stats.failed, "last_host_ns": stats.last_host_ns})
            session.set_stream_stats(name, **extra)
        if self._fatal is not None:
            status = "aborted"
        self.event("stop", reason=self.stop_reason or "stopped", status=status)
        session.close(status, stop_reason=self.stop_reason or "stopped", failed_streams=failed, error=self._fatal)
        if self.guide is not None and status == "complete":
            labels = write_derived_labels(self.path, len(self.procedure.stages))
            if labels is not None:
                logger.info("stage labels from the operator's confirmations: %s", labels)
        logger.info("session %s closed: %s (%s)", self.path, status, self.stop_reason)

    def stats(self) -> dict[str, StreamStats]:
        """Live figures per stream (after :meth:`run`: final)."""
        return dict(self._stats)


__all__ = ["Observer", "Recorder", "StreamStats", "estimated_bytes_per_s"]
