"""Clocks during capture: a device clock mapped onto the host clock, and frame-interval watching.

Every frame gets a host monotonic timestamp (int nanoseconds). A camera with its own clock (the
Azure Kinect stamps each capture in device microseconds) gives a better capture time than the
moment the frame reached the host, which includes USB and driver latency with jitter of several
milliseconds, but its clock runs at its own rate: it drifts against the host by up to hundreds of
milliseconds over a quarter of an hour. :class:`ClockAligner` estimates offset and drift online
from ``(device time, arrival time)`` pairs.

Arrival = capture + latency with latency >= 0, so ``arrival - device`` is the clock offset plus a
latency that is often near its smallest value. Per bin of ``bin_s`` seconds the aligner keeps the
minimum of ``arrival - device`` (the lower envelope) and fits a straight line through the minima of
the last ``window_s`` seconds: its slope is the drift, its value the offset. A device time maps to
``device + offset(device)``; the result is never later than the frame's arrival.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)

NS = 1_000_000_000


@dataclass(frozen=True)
class ClockFit:
    """``host_ns = device_ns + offset_ns + drift * (device_ns - device0_ns)``.

    Attributes
    ----------
    offset_ns
        Host minus device at ``device0_ns`` (includes the smallest transport latency seen).
    drift
        Host seconds gained per device second (``80e-6`` is 80 ppm).
    device0_ns
        Reference device time, nanoseconds.
    """

    offset_ns: float
    drift: float
    device0_ns: int

    def to_host(self, device_ns: np.ndarray | int) -> np.ndarray:
        """Host nanoseconds (int64) of device nanoseconds."""
        d = np.asarray(device_ns, dtype=np.int64)
        return d + np.rint(self.offset_ns + self.drift * (d - self.device0_ns).astype(np.float64)).astype(np.int64)


def fit_lower_envelope(bin_device_ns: np.ndarray, bin_min_ns: np.ndarray, min_fit_bins: int = 10) -> ClockFit:
    """Least-squares line through per-bin minima of ``arrival - device``, lowered onto the envelope.

    Parameters
    ----------
    bin_device_ns
        ``(B,)`` int64 device time of each bin's minimum; the last bin may still be filling.
    bin_min_ns
        ``(B,)`` int64 minimum of ``arrival - device`` in each bin.
    min_fit_bins
        Complete bins needed before a drift is fitted; before that the offset is the smallest
        minimum and the drift 0 (a slope from a few seconds of jittery minima is worse than none:
        300 ppm over 10 s is 3 ms).
    """
    d0 = int(bin_device_ns[0])
    x = (bin_device_ns - d0).astype(np.float64)
    y = bin_min_ns.astype(np.float64)
    complete = bin_device_ns.shape[0] - 1  # the newest bin may not have seen its smallest latency yet
    if complete < min_fit_bins or np.ptp(x[:complete]) <= 0:
        return ClockFit(float(y.min()), 0.0, d0)
    slope, intercept = np.polyfit(x[:complete], y[:complete], 1)
    # A line through the minima can sit above some minima; lower it onto the envelope.
    intercept += float(np.min(y - (intercept + slope * x)))
    return ClockFit(float(intercept), float(slope), d0)


class ClockAligner:
    """Online estimate of a device clock's offset and drift against the host clock.

    Parameters
    ----------
    bin_s
        Length of one envelope bin, seconds of device time.
    window_s
        Bins older than this (device seconds) no longer shape the fit.
    """

    def __init__(self, bin_s: float = 1.0, window_s: float = 300.0) -> None:
        if bin_s <= 0 or window_s < 2 * bin_s:
            raise ValueError(f"need bin_s > 0 and window_s >= 2 * bin_s, got {bin_s}, {window_s}")
        self.bin_ns = round(bin_s * NS)
        self.window_bins = int(window_s / bin_s)
        self._bins: list[tuple[int, int, int]] = []  # (bin index, device ns of the minimum, minimum)
        self._fit: ClockFit | None = None
        self._last_host: int | None = None
        self.pairs = 0

    def add(self, device_ns: int, arrival_ns: int) -> int:
        """Add one frame's device time and host arrival time; return its capture time on the host clock."""
        device_ns, arrival_ns = int(device_ns), int(arrival_ns)
        self.pairs += 1
        diff = arrival_ns - device_ns
        index = device_ns // self.bin_ns
        if self._bins and self._bins[-1][0] == index:
            if diff < self._bins[-1][2]:
                self._bins[-1] = (index, device_ns, diff)
                self._refit()
        else:
            self._bins.append((index, device_ns, diff))
            if len(self._bins) > self.window_bins:
                del self._bins[0]
            self._refit()
        assert self._fit is not None
        host = int(self._fit.to_host(device_ns))
        host = min(host, arrival_ns)  # a frame is never captured after it arrived
        if self._last_host is not None and host <= self._last_host:
            host = self._last_host + 1
        self._last_host = host
        return host

    def _refit(self) -> None:
        b = np.array(self._bins, dtype=np.int64)
        self._fit = fit_lower_envelope(b[:, 1], b[:, 2])

    @property
    def fit(self) -> ClockFit | None:
        """The current fit (``None`` before the first frame)."""
        return self._fit

    def summary(self) -> dict[str, float | int]:
        """Figures for ``session.json``: drift in ppm, offset, pairs and bins used."""
        if self._fit is None:
            return {"pairs": 0}
        return {
            "drift_ppm": round(self._fit.drift * 1e6, 3),
            "offset_ns": round(self._fit.offset_ns),
            "device0_ns": self._fit.device0_ns,
            "pairs": self.pairs,
            "bins": len(self._bins),
        }


@dataclass
class IntervalMonitor:
    """Watch one stream's frame intervals live: frames missed by the source and late frames.

    With device timestamps (``device_clock``) the intervals are exact: a gap of ``g`` nominal
    periods means ``round(g) - 1`` frames were missed. Host arrival times carry scheduling and
    driver jitter, and a driver that was read late hands over its buffered frames in a burst, so
    there a frame counts as missed only while the stream is behind its nominal rate:
    ``missed = periods elapsed + 1 - frames received`` (never negative; a gap is an interval of
    three periods or more). Either way an interval of
    more than ``late_factor`` periods (and, with host times, less than a real gap) is a late frame.

    Attributes
    ----------
    period_ns
        Nominal frame period.
    device_clock
        Whether the observed times are device timestamps.
    """

    period_ns: int
    device_clock: bool = False
    late_factor: float = 1.25
    missed: int = 0
    late: int = 0
    gaps: int = 0
    received: int = 0
    _first: int | None = None
    _last: int | None = None

    def observe(self, time_ns: int) -> int:
        """Record one frame's time; return how many more frames now count as missed."""
        time_ns = int(time_ns)
        before = self.missed
        self.received += 1
        if self._last is None:
            self._first = self._last = time_ns
            return 0
        ratio = (time_ns - self._last) / self.period_ns
        self._last = time_ns
        if self.device_clock:
            if ratio >= 1.5:
                self.missed += round(ratio) - 1
                self.gaps += 1
            elif ratio >= self.late_factor:
                self.late += 1
            return self.missed - before
        assert self._first is not None
        behind = max(0, round((time_ns - self._first) / self.period_ns) + 1 - self.received)
        if ratio >= self.late_factor:
            self.late += 1
        if ratio >= 3.0:
            self.gaps += 1
        self.missed = behind  # a burst of buffered frames after a late read brings it back down
        return max(0, self.missed - before)


__all__ = ["ClockAligner", "ClockFit", "IntervalMonitor", "fit_lower_envelope"]
