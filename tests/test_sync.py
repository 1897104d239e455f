from __future__ import annotations

import numpy as np
import pytest

from analysis.pipeline.sync import estimate_dropped, match_frame_sets, nearest_unique, read_frame_sets, write_frame_sets
from recorder.config import SyncSettings
from recorder.errors import ConfigError

NS = 1_000_000_000


def _clock(n: int, fps: float, start_ns: int = 5 * NS, jitter_ms: float = 0.0, drift_ppm: float = 0.0, seed: int = 0) -> np.ndarray:
    """Host timestamps of a camera: nominal period, optional Gaussian jitter and a clock drift."""
    rng = np.random.default_rng(seed)
    t = start_ns + np.arange(n) * (NS / fps) * (1 + drift_ppm * 1e-6)
    t = t + rng.normal(0.0, jitter_ms * 1e6, n)
    return np.sort(np.rint(t).astype(np.int64))


def _stats(sets, name):
    return next(s for s in sets.stats if s.name == name)


def test_identical_clocks_give_complete_sets() -> None:
    t = _clock(300, 30)
    sets = match_frame_sets({"kinect": t, "left": t.copy(), "right": t.copy()}, {"kinect": 30, "left": 30, "right": 30})
    assert len(sets) == 300 and sets.complete.all()
    for name in ("left", "right"):
        np.testing.assert_array_equal(sets.frame_index[name].data, np.arange(300))
        assert _stats(sets, name).skew_max_ms == 0.0 and _stats(sets, name).dropped == 0


def test_drops_are_counted_and_masked() -> None:
    t = _clock(300, 30)
    keep = np.ones(300, bool)
    keep[[10, 11, 12, 100, 250]] = False
    sets = match_frame_sets({"kinect": t, "left": t[keep]}, {"kinect": 30, "left": 30})
    s = _stats(sets, "left")
    assert s.dropped == 5 and s.missing_sets == 5 and s.unmatched == 0 and s.matched == 295
    assert np.flatnonzero(np.ma.getmaskarray(sets.frame_index["left"])).tolist() == [10, 11, 12, 100, 250]
    assert int(sets.complete.sum()) == 295


def test_jitter_skew_statistics() -> None:
    ref = _clock(3000, 30, jitter_ms=1.0, seed=1)
    other = _clock(3000, 30, start_ns=5 * NS + 2_000_000, jitter_ms=1.0, seed=2)  # 2 ms late
    sets = match_frame_sets({"kinect": ref, "left": other}, {"kinect": 30, "left": 30})
    s = _stats(sets, "left")
    assert s.matched == 3000
    assert 1.8 < s.skew_median_ms < 2.2  # the constant offset
    assert 3.5 < s.skew_p95_ms < 6.0  # 2 ms + 1.96 * sqrt(2) * 1 ms ~ 4.8 ms
    assert s.skew_max_ms < 16.7


def test_clock_drift_shows_in_skew() -> None:
    n = 30 * 60  # one minute
    ref = _clock(n, 30)
    drifting = _clock(n, 30, drift_ppm=100)  # +6 ms over the minute
    sets = match_frame_sets({"kinect": ref, "left": drifting}, {"kinect": 30, "left": 30})
    s = _stats(sets, "left")
    assert s.matched == n
    assert 2.5 < s.skew_median_ms < 3.5
    assert 5.5 < s.skew_max_ms < 6.1
    skew_ms = sets.skew_ns["left"].compressed() / 1e6
    assert skew_ms[-1] > skew_ms[0] + 5  # grows over time


def test_offset_past_half_a_period_matches_the_neighbour_or_nothing() -> None:
    ref = _clock(300, 30)
    late = ref + 20_000_000  # 20 ms late: more than half a period, never the right frame
    sets = match_frame_sets({"kinect": ref, "left": late}, {"kinect": 30, "left": 30}, SyncSettings(tolerance_periods=0.5))
    s = _stats(sets, "left")
    # each late frame is 13.3 ms before the *next* reference frame: matched one frame off, within tolerance
    assert s.matched == 299 and abs(s.skew_median_ms + 13.33) < 0.05
    tight = match_frame_sets({"kinect": ref, "left": late}, {"kinect": 30, "left": 30}, SyncSettings(tolerance_periods=0.3))
    assert _stats(tight, "left").matched == 0 and _stats(tight, "left").unmatched == 300


def test_different_frame_rates_use_the_slowest_reference() -> None:
    fast = _clock(600, 30, jitter_ms=0.5, seed=3)
    slow = _clock(300, 15, start_ns=5 * NS + 1_000_000, jitter_ms=0.5, seed=4)
    sets = match_frame_sets({"kinect": fast, "left": slow}, {"kinect": 30, "left": 15})
    assert sets.reference == "left" and len(sets) == 300
    assert sets.tolerance_ns == round(0.5 * NS / 15)
    s = _stats(sets, "kinect")
    assert s.matched == 300 and s.unmatched == 300 and s.missing_sets == 0
    assert abs(s.skew_median_ms + 1.0) < 0.3
    # each chosen 30 fps frame is an even one (aligned with the 15 fps clock)
    assert np.all(sets.frame_index["kinect"].compressed() % 2 == 0)
    forced = match_frame_sets({"kinect": fast, "left": slow}, {"kinect": 30, "left": 15}, SyncSettings(reference="kinect"))
    assert forced.reference == "kinect" and _stats(forced, "left").missing_sets == 300
    with pytest.raises(ConfigError, match="no stream named 'top'"):
        match_frame_sets({"kinect": fast}, {"kinect": 30}, SyncSettings(reference="top"))


def test_one_to_one_keeps_the_closer_claim() -> None:
    ref = np.array([0, 30, 60], np.int64) * 1_000_000
    stream = np.array([14, 62], np.int64) * 1_000_000  # 14 ms is nearest to both 0 (14) and 30 (16)
    idx, skew = nearest_unique(ref, stream, 20_000_000)
    assert idx.tolist() == [0, None, 1]
    assert skew.tolist() == [14_000_000, None, 2_000_000]


def test_estimate_dropped() -> None:
    t = _clock(100, 30)
    assert estimate_dropped(t) == 0
    assert estimate_dropped(np.delete(t, [5, 6, 7, 50])) == 4
    assert estimate_dropped(t[:2]) == 0


def test_parquet_round_trip(tmp_path) -> None:
    t = _clock(90, 30)
    sets = match_frame_sets({"kinect": t, "left": np.delete(t, [3, 4]), "right": t + 1_000_000}, {"kinect": 30, "left": 30, "right": 30})
    path = tmp_path / "sync.parquet"
    write_frame_sets(sets, path)
    back = read_frame_sets(path)
    assert back.reference == sets.reference and back.stats == sets.stats
    np.testing.assert_array_equal(back.time_ns, sets.time_ns)
    for name in sets.streams:
        assert back.frame_index[name].tolist() == sets.frame_index[name].tolist()
        assert back.skew_ns[name].tolist() == sets.skew_ns[name].tolist()
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    assert table.column("frame.left").null_count == 2
