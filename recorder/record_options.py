"""How to record a SESSION (:class:`RecordOptions`) and the error raised when recording cannot start."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from recorder.errors import AsmcheckError

#: how long a guided recording goes on after "Assembly complete" (s); see :attr:`RecordOptions.stop_delay_s`
STOP_DELAY_S = 3.0


class RecorderError(AsmcheckError):
    """Recording cannot start (no disk space, sources that do not match the rig)."""


@dataclass(frozen=True)
class RecordOptions:
    """How to record.

    Attributes
    ----------
    duration_s
        Stop after this many seconds; ``None``: until stopped (key, signal, assembly complete).
    segment_s
        Seconds per video segment file.
    queue_s
        Depth of each writer queue in seconds of frames; also the most a SIGKILL can lose.
    read_timeout_s
        How long one source read may block.
    stall_s
        A source silent for this long is reported as stalled.
    min_free_mb
        Stop cleanly (status ``aborted``, reason ``disk low``) when free space falls below this.
    disk_check_s
        How often free space is checked.
    tap_fps
        How often observers (live view, live analysis, calibration capture) get the newest frame set.
    stop_when_complete
        With guidance, stop :attr:`stop_delay_s` after "Assembly complete".
    stop_delay_s
        How long a guided recording goes on after "Assembly complete". The analysis takes a stage
        only after ``settings.stages.n_stable`` frame sets that show it (1 s at the default 10 and
        10 frame sets a second), and a small last part shows only once the hand has left it; a
        recording that stops sooner ends, for the analysis, with its last action never completed.
    wait_for_start
        Open the devices, then wait for the operator's start key (``"next"`` on
        :attr:`~recorder.capture.Recorder.commands`) before the session is created; a stop before it writes nothing.
    station
        Free text naming the station, stored in ``session.json``.
    mode
        ``"assembly"`` or ``"calibration"``.
    every
        Stream name -> n: write only every n-th frame of that stream (e.g. ``{"kinect_depth": 2}``
        records depth at half rate where a machine cannot encode it at full rate).
    colour_quality
        MJPEG quantiser of colour streams (2 best .. 31 smallest and fastest).
    """

    duration_s: float | None = None
    segment_s: float = 1.0
    queue_s: float = 0.5
    read_timeout_s: float = 0.5
    stall_s: float = 2.0
    min_free_mb: float = 500.0
    disk_check_s: float = 1.0
    tap_fps: float = 5.0
    stop_when_complete: bool = True
    stop_delay_s: float = STOP_DELAY_S
    wait_for_start: bool = False
    station: str = ""
    mode: str = "assembly"
    every: Mapping[str, int] = field(default_factory=dict)
    colour_quality: int = 3

    def __post_init__(self) -> None:
        if any(int(n) < 1 for n in self.every.values()):
            raise RecorderError(None, f"every: expected positive frame steps, got {dict(self.every)}")
        if self.duration_s is not None and self.duration_s <= 0:
            raise RecorderError(None, f"--duration {self.duration_s:g}: expected a positive number of seconds")
        for name in ("segment_s", "queue_s", "read_timeout_s", "stall_s", "disk_check_s", "tap_fps", "stop_delay_s"):
            if getattr(self, name) <= 0:
                raise RecorderError(None, f"{name} must be positive, got {getattr(self, name)}")


__all__ = ["STOP_DELAY_S", "RecordOptions", "RecorderError"]
