"""Sync step: group the frames of all streams into frame sets by nearest host timestamp.

One frame set per frame of the reference stream (by default the stream with the lowest frame
rate, so every frame set can be complete). Each other stream contributes its frame nearest in
host time, if it lies within the tolerance (default half a reference frame period) and no other
frame set claims that frame with a smaller offset. A stream absent from a frame set is masked,
never filled.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from analysis.pipeline.context import StepContext
from recorder.arrays import check_shape
from recorder.config import SyncSettings
from recorder.errors import ConfigError, SessionError

logger = logging.getLogger(__name__)

OUTPUT = "sync.parquet"


@dataclass(frozen=True)
class StreamSyncStats:
    """How one stream fared in the frame sets.

    Attributes
    ----------
    name
        Stream name.
    frames
        Frames in the stream.
    matched
        Frames used in a frame set.
    unmatched
        Frames used in no frame set (too far from every reference time, or lost to a closer frame).
    dropped
        Frames estimated missing from the stream itself: gaps in its timestamps longer than
        1.5 of its median frame interval, counted in intervals.
    missing_sets
        Frame sets that lack this stream.
    skew_median_ms, skew_p95_ms, skew_max_ms
        Median of the signed offset (stream minus reference) and the 95th percentile and maximum
        of its magnitude, milliseconds, over matched frames (NaN if none).
    """

    name: str
    frames: int
    matched: int
    unmatched: int
    dropped: int
    missing_sets: int
    skew_median_ms: float
    skew_p95_ms: float
    skew_max_ms: float


@dataclass(frozen=True)
class FrameSets:
    """The frame sets of a session.

    Attributes
    ----------
    reference
        Name of the stream whose frames define the sets.
    time_ns
        ``(S,)`` int64, host time of each set (the reference frame's), nanoseconds.
    frame_index
        Per stream, ``(S,)`` masked int64: the frame of that stream in each set (masked = absent).
    skew_ns
        Per stream, ``(S,)`` masked int64: that frame's host time minus ``time_ns``.
    stats
        Per-stream statistics, in stream order.
    tolerance_ns
        Largest accepted ``|skew|``.
    """

    reference: str
    time_ns: np.ndarray
    frame_index: dict[str, np.ma.MaskedArray]
    skew_ns: dict[str, np.ma.MaskedArray]
    stats: tuple[StreamSyncStats, ...]
    tolerance_ns: int

    def __len__(self) -> int:
        return int(self.time_ns.shape[0])

    @property
    def streams(self) -> tuple[str, ...]:
        """Stream names in order."""
        return tuple(self.frame_index)

    @property
    def complete(self) -> np.ndarray:
        """``(S,)`` bool: every stream present."""
        present = [~np.ma.getmaskarray(v) for v in self.frame_index.values()]
        return np.logical_and.reduce(present)


def estimate_dropped(host_time_ns: np.ndarray) -> int:
    """Frames missing from a stream, estimated from gaps in its timestamps.

    Parameters
    ----------
    host_time_ns
        ``(N,)`` increasing int64 nanoseconds.

    Returns
    -------
    Sum over intervals longer than 1.5 median intervals of ``round(interval / median) - 1``.
    """
    if host_time_ns.shape[0] < 3:
        return 0
    dt = np.diff(host_time_ns).astype(np.float64)
    period = float(np.median(dt))
    gaps = dt[dt > 1.5 * period]
    return int(np.sum(np.rint(gaps / period) - 1))


def nearest_unique(reference_ns: np.ndarray, stream_ns: np.ndarray, tolerance_ns: int) -> tuple[np.ma.MaskedArray, np.ma.MaskedArray]:
    """Match each reference time to the nearest stream frame, one-to-one, within a tolerance.

    Parameters
    ----------
    reference_ns
        ``(S,)`` increasing int64 nanoseconds.
    stream_ns
        ``(N,)`` increasing int64 nanoseconds.
    tolerance_ns
        Largest accepted ``|stream - reference|``.

    Returns
    -------
    frame_index, skew_ns : ``(S,)`` masked int64 arrays; masked where no frame matched. When two
    reference times pick the same frame, the closer one keeps it.
    """
    check_shape("reference_ns", reference_ns, ("S",))
    check_shape("stream_ns", stream_ns, ("N",))
    S, N = reference_ns.shape[0], stream_ns.shape[0]
    if N == 0 or S == 0:
        empty = np.ma.masked_all(S, dtype=np.int64)
        return empty, empty.copy()
    right = np.clip(np.searchsorted(stream_ns, reference_ns), 0, N - 1)
    left = np.clip(right - 1, 0, N - 1)
    d_right = np.abs(stream_ns[right] - reference_ns)
    d_left = np.abs(stream_ns[left] - reference_ns)
    pick = np.where(d_left <= d_right, left, right)
    skew = stream_ns[pick] - reference_ns
    ok = np.abs(skew) <= tolerance_ns
    # one-to-one: among sets claiming the same frame, the smallest |skew| wins
    cand = np.flatnonzero(ok)
    order = cand[np.lexsort((np.abs(skew[cand]), pick[cand]))]
    first = np.ones(order.shape[0], bool)
    first[1:] = pick[order][1:] != pick[order][:-1]
    keep = np.zeros(S, bool)
    keep[order[first]] = True
    return np.ma.array(pick, mask=~keep), np.ma.array(skew, mask=~keep)


def choose_reference(fps: Mapping[str, float], requested: str = "") -> str:
    """The reference stream: ``requested`` if given, else the lowest nominal rate (first on ties)."""
    if requested:
        if requested not in fps:
            raise ConfigError(None, f"settings.sync.reference: no stream named {requested!r} (streams: {', '.join(fps)})")
        return requested
    return min(fps, key=lambda name: fps[name])


def match_frame_sets(
    host_time_ns: Mapping[str, np.ndarray],
    fps: Mapping[str, float],
    settings: SyncSettings | None = None,
) -> FrameSets:
    """Build frame sets from per-stream host timestamps.

    Parameters
    ----------
    host_time_ns
        Per stream, ``(N_s,)`` increasing int64 nanoseconds on the host monotonic clock.
    fps
        Nominal frame rate per stream (picks the reference and its period).
    settings
        Tolerance and reference choice.

    Returns
    -------
    The frame sets and per-stream statistics.
    """
    settings = SyncSettings() if settings is None else settings
    if set(host_time_ns) != set(fps):
        raise ValueError(f"host_time_ns and fps name different streams: {sorted(host_time_ns)} vs {sorted(fps)}")
    reference = choose_reference(fps, settings.reference)
    ref_ns = np.asarray(host_time_ns[reference], dtype=np.int64)
    tolerance_ns = round(settings.tolerance_periods * 1e9 / fps[reference])
    frames: dict[str, np.ma.MaskedArray] = {}
    skews: dict[str, np.ma.MaskedArray] = {}
    stats = []
    for name, ts in host_time_ns.items():
        ts = np.asarray(ts, dtype=np.int64)
        if name == reference:
            idx = np.ma.array(np.arange(ts.shape[0], dtype=np.int64), mask=np.zeros(ts.shape[0], bool))
            skew = np.ma.array(np.zeros(ts.shape[0], np.int64), mask=np.zeros(ts.shape[0], bool))
        else:
            idx, skew = nearest_unique(ref_ns, ts, tolerance_ns)
        frames[name], skews[name] = idx, skew
        matched = int(idx.count())
        values = skew.compressed().astype(np.float64) / 1e6
        stats.append(
            StreamSyncStats(
                name=name,
                frames=int(ts.shape[0]),
                matched=matched,
                unmatched=int(ts.shape[0]) - matched,
                dropped=estimate_dropped(ts),
                missing_sets=int(ref_ns.shape[0]) - matched,
                skew_median_ms=float(np.median(values)) if values.size else float("nan"),
                skew_p95_ms=float(np.percentile(np.abs(values), 95)) if values.size else float("nan"),
                skew_max_ms=float(np.max(np.abs(values))) if values.size else float("nan"),
            )
        )
    return FrameSets(reference, ref_ns, frames, skews, tuple(stats), tolerance_ns)


# --- on disk ---------------------------------------------------------------------------------


def write_frame_sets(sets: FrameSets, path: Path) -> None:
    """Write frame sets to Parquet (statistics and reference in the schema metadata)."""
    columns = {
        "set_index": pa.array(np.arange(len(sets), dtype=np.int64)),
        "time_ns": pa.array(sets.time_ns),
        "complete": pa.array(sets.complete),
    }
    for name in sets.streams:
        idx, skew = sets.frame_index[name], sets.skew_ns[name]
        columns[f"frame.{name}"] = pa.array(idx.data, mask=np.ma.getmaskarray(idx))
        columns[f"skew_ns.{name}"] = pa.array(skew.data, mask=np.ma.getmaskarray(skew))
    meta = {"reference": sets.reference, "tolerance_ns": sets.tolerance_ns, "streams": [asdict(s) for s in sets.stats]}
    table = pa.table(columns).replace_schema_metadata({"asmcheck.sync": json.dumps(meta)})
    pq.write_table(table, path)


def read_frame_sets(path: Path) -> FrameSets:
    """Read frame sets written by :func:`write_frame_sets`."""
    try:
        table = pq.read_table(path)
        meta = json.loads(table.schema.metadata[b"asmcheck.sync"])
    except FileNotFoundError:
        raise SessionError(path, "missing: run `asmcheck analyze` (step sync) first") from None
    except (OSError, KeyError, ValueError, pa.ArrowInvalid) as exc:
        raise SessionError(path, f"not a sync table written by asmcheck ({exc})") from None
    frames, skews = {}, {}
    for s in meta["streams"]:
        name = s["name"]
        for key, store in ((f"frame.{name}", frames), (f"skew_ns.{name}", skews)):
            col = table.column(key)
            mask = col.is_null().to_numpy(zero_copy_only=False)
            store[name] = np.ma.array(col.fill_null(0).to_numpy().astype(np.int64), mask=mask)
    stats = tuple(StreamSyncStats(**s) for s in meta["streams"])
    return FrameSets(meta["reference"], table.column("time_ns").to_numpy().astype(np.int64), frames, skews, stats, int(meta["tolerance_ns"]))


def summary_lines(sets: FrameSets) -> list[str]:
    """A terminal table of the per-stream statistics."""
    lines = [
        f"{len(sets)} frame sets, reference {sets.reference!r}, tolerance {sets.tolerance_ns / 1e6:.1f} ms, {int(sets.complete.sum())} complete",
        f"  {'stream':<14}{'frames':>8}{'matched':>9}{'unmatched':>10}{'dropped':>9}{'missing':>9}{'skew med':>10}{'p95':>8}{'max':>8}  (ms)",
    ]
    for s in sets.stats:
        lines.append(
            f"  {s.name:<14}{s.frames:>8}{s.matched:>9}{s.unmatched:>10}{s.dropped:>9}{s.missing_sets:>9}"
            f"{s.skew_median_ms:>10.2f}{s.skew_p95_ms:>8.2f}{s.skew_max_ms:>8.2f}"
        )
    return lines


def run(ctx: StepContext) -> list[str]:
    """The pipeline step: read every stream's timestamps, write ``analysis/sync.parquet``."""
    session = ctx.session
    names: Sequence[str] = list(session.streams)
    stamps = {}
    for i, name in enumerate(names):
        stamps[name] = session.timestamps(name).host_time_ns
        ctx.progress(i + 1, len(names))
    sets = match_frame_sets(stamps, {n: session.streams[n].spec.fps for n in names}, ctx.procedure.settings.sync)
    if len(sets) == 0:
        raise SessionError(session.path, f"reference stream {sets.reference!r} has no frames: nothing to synchronise")
    write_frame_sets(sets, ctx.output(OUTPUT))
    return summary_lines(sets)
