"""Device clocks on the host's time line, and the frame interval monitor that counts missed and late frames."""

from __future__ import annotations

import numpy as np

from recorder.clock import ClockAligner, IntervalMonitor

NS = 1_000_000_000


def test_clock_aligner_follows_a_drifting_device_clock() -> None:
    """15 minutes at 30 fps, 300 ppm drift (270 ms over the run), 2-20 ms latency: capture times within 3 ms."""
    rng = np.random.default_rng(1)
    n = 15 * 60 * 30
    capture_host = 5 * NS + np.arange(n) * (NS // 30)
    device = 77 * NS + np.rint((capture_host - capture_host[0]) * (1 - 300e-6)).astype(np.int64)
    arrival = capture_host + (2e6 + rng.exponential(6e6, n)).astype(np.int64)
    aligner = ClockAligner()
    mapped = np.array([aligner.add(int(d), int(a)) for d, a in zip(device, arrival)])
    err = (mapped - capture_host) / 1e6  # ms; the constant smallest latency (2 ms) cannot be observed
    assert abs(np.median(err[300:]) - 2.0) < 1.0
    assert np.abs(err[300:] - 2.0).max() < 3.0
    assert np.all(np.diff(mapped) > 0) and np.all(mapped <= arrival)
    assert abs(aligner.summary()["drift_ppm"] - 300.0 / (1 - 300e-6)) < 5.0
    naive = (arrival - capture_host) / 1e6  # host arrival stamps: jitter of the latency itself
    assert np.std(err[300:]) < np.std(naive) / 20


def test_interval_monitor_counts_missed_and_late() -> None:
    mon = IntervalMonitor(period_ns=33_333_333, device_clock=True)
    times = [0, 33, 67, 100, 167, 200, 245, 367]  # ms: one missed (100->167), a late one (200->245), three missed (245->367)
    missed = [mon.observe(t * 1_000_000) for t in times]
    assert missed == [0, 0, 0, 0, 1, 0, 0, 3]
    assert (mon.missed, mon.late, mon.gaps) == (4, 1, 2)
    # host arrival times: a frame read 40 ms late and the buffered next one right after is not a loss
    host = IntervalMonitor(period_ns=33_333_333)
    for t in [0, 33, 67, 140, 141, 167, 200, 233]:
        host.observe(t * 1_000_000)
    assert (host.missed, host.late) == (0, 1)
    for t in [400, 433]:  # 233 -> 400: four frames never came
        host.observe(t * 1_000_000)
    assert host.missed == 4
