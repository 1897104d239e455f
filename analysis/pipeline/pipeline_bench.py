"""Pipeline benchmark: every step of ``analyze`` on one session, from scratch, per settings variant.

Each variant runs on a scratch copy of the session that links its streams; the seconds and frame
sets per second of every step and in total, the real-time factor and the peak resident memory of
the process tree (:class:`PeakMemory`, the view workers included) are reported side by side.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path


def _tree_rss(proc) -> int:
    """Resident bytes of a process and all its children."""
    import psutil

    total = 0
    for p in [proc, *proc.children(recursive=True)]:
        try:
            total += p.memory_info().rss
        except psutil.Error:
            continue
    return total


class PeakMemory:
    """Samples the resident memory of this process and its children (the view workers) in a thread; ``peak`` in bytes."""

    def __init__(self, interval_s: float = 0.2) -> None:
        import threading

        import psutil

        self.interval_s = interval_s
        self.peak = 0
        self._proc = psutil.Process()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="peak-memory", daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _tree_rss(self._proc))
            self._stop.wait(self.interval_s)

    def __enter__(self) -> PeakMemory:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _tree_rss(self._proc))


def _scratch_copy(session_path: Path, dest: Path) -> Path:
    """A SESSION folder at ``dest`` that shares ``session_path``'s streams (symlinks) but has its own empty ``analysis/``."""
    import shutil

    dest.mkdir(parents=True)
    for item in Path(session_path).iterdir():
        if item.name == "analysis":
            continue
        if item.is_dir():
            (dest / item.name).symlink_to(item.resolve(), target_is_directory=True)
        else:
            shutil.copy2(item, dest / item.name)
    return dest


@dataclass(frozen=True)
class PipelineVariant:
    """One configuration of the pipeline benchmark: setting overrides, and processes for the views (``None``: one per CPU)."""

    name: str
    overrides: tuple[str, ...] = ()
    workers: int | None = None


def _rate(seconds: float, frame_sets: int, fps: float) -> str:
    rate = frame_sets / seconds if seconds > 0 else float("inf")
    return f"{seconds:6.1f} s {rate:7.1f} sets/s {rate / fps:5.2f}x"


def pipeline_benchmark(
    session_path: Path,
    steps: list,
    variants: list[PipelineVariant],
    procedure_path: Path | None = None,
    workdir: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Every step of ``analyze`` on one session, from scratch, once per settings variant (same run).

    Parameters
    ----------
    session_path
        The SESSION to analyse; it is not modified (each variant runs on a scratch copy that links its streams).
    steps
        The steps, in order (the CLI passes the analysis steps plus the review recording).
    variants
        The configurations, e.g. the defaults and a baseline with the views one after another.
    procedure_path
        Procedure file replacing the session's own.
    progress
        Called with one line per finished variant.

    Returns
    -------
    Per variant: seconds and frame sets per second per step and in total, the real-time factor
    (frame sets per second / the reference stream's rate) and the peak resident memory of the
    process tree (the view workers included).
    """
    from analysis.pipeline.runner import run_pipeline
    from analysis.pipeline.sync import read_frame_sets
    from recorder.session import open_session

    session = open_session(session_path)
    ref = session.streams[session.rig().world_camera]
    fps = ref.spec.fps
    rows = []
    with tempfile.TemporaryDirectory(prefix="asmcheck-bench-pipeline-", dir=workdir) as tmp:
        for k, variant in enumerate(variants):
            scratch = _scratch_copy(session_path, Path(tmp) / f"v{k}")
            t0 = time.perf_counter()
            with PeakMemory() as mem:
                outcomes = run_pipeline(scratch, steps=steps, procedure_path=procedure_path, overrides=variant.overrides, workers=variant.workers)
            total = time.perf_counter() - t0
            T = len(read_frame_sets(scratch / "analysis" / "sync.parquet"))
            per_step = [{"step": o.name, "seconds": o.seconds} if o.status == "ran" else {"step": o.name, "skipped": o.reason} for o in outcomes]
            row = {"variant": variant.name, "overrides": list(variant.overrides), "workers": variant.workers, "steps": per_step, "total_s": total}
            rows.append({**row, "sets_per_s": T / total, "peak_mb": mem.peak / 1e6})
            if progress is not None:
                progress(f"{variant.name}: {total:.1f} s, {T / total:.1f} frame sets/s, peak {mem.peak / 1e6:.0f} MB")
    ts = session.timestamps(ref.name).host_time_ns
    duration = (ts[-1] - ts[0]) / 1e9
    return {"session": str(session_path), "frame_sets": T, "fps": fps, "duration_s": duration, "cpus": os.cpu_count(), "rows": rows}


def pipeline_lines(r: dict) -> list[str]:
    """The pipeline benchmark as a table per step, the profile of the slowest steps, and a one-line summary."""
    names = [row["variant"] for row in r["rows"]]
    lines = [
        f"session {r['session']}: {r['frame_sets']} frame sets ({r['duration_s']:.0f} s at {r['fps']:g} fps), {r['cpus']} CPUs;"
        f" real time = {r['fps']:g} frame sets/s",
        f"  {'step':<12}" + "".join(f" {n[:34]:>34}" for n in names),
    ]
    T, fps = r["frame_sets"], r["fps"]
    steps = [s["step"] for s in r["rows"][0]["steps"]]
    for i, step in enumerate(steps):
        cells = ["skipped" if "skipped" in s else _rate(s["seconds"], T, fps) for s in (row["steps"][i] for row in r["rows"])]
        lines.append(f"  {step:<12}" + "".join(f" {c:>34}" for c in cells))
    lines.append(f"  {'total':<12}" + "".join(f" {_rate(row['total_s'], T, fps):>34}" for row in r["rows"]))
    lines.append(f"  {'peak memory':<12}" + "".join(f" {row['peak_mb']:>29.0f} MB" for row in r["rows"]))
    first = r["rows"][0]
    for s in first["steps"]:
        if "skipped" in s:
            lines.append(f"  {s['step']} skipped: {s['skipped']}")
    ran = sorted((s for s in first["steps"] if "seconds" in s), key=lambda s: -s["seconds"])
    lines.append("  where the time goes (" + first["variant"] + "): " + ", ".join(f"{s['step']} {100 * s['seconds'] / first['total_s']:.0f}%" for s in ran[:3]))
    summary = [f"{row['variant']} {row['sets_per_s'] / fps:.2f}x real time ({row['sets_per_s']:.1f} sets/s), peak {row['peak_mb']:.0f} MB" for row in r["rows"]]
    lines.append("pipeline: " + ", ".join(summary))
    return lines
