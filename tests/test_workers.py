"""Process pools: a parent killed by SIGKILL (or the OOM killer) leaves no worker running (Linux)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import psutil
import pyarrow.parquet as pq
import pytest
from conftest import DETECTION, REPO, needs_hand_model

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's (not guaranteed elsewhere)")

POOL = textwrap.dedent(
    """
    import time
    from analysis.pipeline.workers import worker_pool

    with worker_pool(2) as pool:
        for f in [pool.submit(time.sleep, 60) for _ in range(2)]:
            pass
        print("started", flush=True)
        time.sleep(60)
    """
)


def _env() -> dict[str, str]:
    return {**os.environ, "COLUMNS": "200", "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}


def _kill_and_wait(proc: subprocess.Popen, children: list[psutil.Process]) -> list[psutil.Process]:
    """SIGKILL ``proc``; the children still alive 5 s later."""
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    _, alive = psutil.wait_procs(children, timeout=5)
    return alive


def _workers(proc: subprocess.Popen, count: int, timeout_s: float) -> list[psutil.Process]:
    """The process tree below ``proc`` once it holds ``count`` spawned pool workers."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        children = psutil.Process(proc.pid).children(recursive=True)
        try:
            spawned = [c for c in children if "spawn_main" in " ".join(c.cmdline())]
        except psutil.NoSuchProcess:
            continue
        if len(spawned) >= count:
            return children
        time.sleep(0.1)
    raise AssertionError(f"no {count} pool workers within {timeout_s:.0f} s")


def test_pool_workers_die_with_a_killed_parent() -> None:
    proc = subprocess.Popen([sys.executable, "-c", POOL], env=_env(), cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "started"
        children = _workers(proc, 2, 60)
        assert _kill_and_wait(proc, children) == []  # the workers and multiprocessing's resource tracker
    finally:
        proc.kill()
        proc.wait()


def _step_started(session: Path, after: str, timeout_s: float) -> None:
    """Wait until the step ``after`` has finished (its manifest is written): the next step is running."""
    manifest = session / "analysis" / ".steps" / f"{after}.json"
    deadline = time.monotonic() + timeout_s
    while not manifest.exists():
        if time.monotonic() > deadline:
            raise AssertionError(f"{manifest} not written within {timeout_s:.0f} s")
        time.sleep(0.05)


def _assert_same_outputs(session: Path, clean: Path) -> None:
    """The keypoint outputs of ``session`` equal those of the clean run, value for value (NaN equals NaN)."""
    with np.load(session / "analysis" / "keypoints2d.npz") as got, np.load(clean / "analysis" / "keypoints2d.npz") as want:
        for key in ("px", "score", "present", "dropped", "time_ns"):
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    for name in ("keypoints3d_raw.parquet", "keypoints3d.parquet"):
        got, want = (pq.read_table(root / "analysis" / name) for root in (session, clean))
        assert got.column_names == want.column_names, name
        for column in want.column_names:
            np.testing.assert_array_equal(got[column].to_numpy(), want[column].to_numpy(), err_msg=f"{name}: {column}")
    assert not list((session / "analysis").rglob("*.incomplete")) and not list((session / "analysis").rglob("*.tmp"))  # nothing half-written left


def _kill_analyze(cmd: list[str], wait: Callable[[subprocess.Popen], None]) -> None:
    """Start ``cmd``, wait with ``wait(proc)`` until it is where it is to be killed, SIGKILL it: nothing of it runs 5 s later."""
    proc = subprocess.Popen(cmd, env=_env(), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait(proc)
        children = psutil.Process(proc.pid).children(recursive=True)
        assert _kill_and_wait(proc, children) == []
    finally:
        proc.kill()
        proc.wait()


@needs_hand_model
@pytest.mark.slow
def test_analyze_killed_in_a_long_step_leaves_no_process_and_reruns_as_a_clean_run(station_session: Path, analysed_session, tmp_path: Path) -> None:
    """SIGKILL (as the OOM killer sends) during keypoints2d (views in spawned workers), then, in the run
    after it, during the review recording: each time nothing is left running 5 s later, and the last
    run gives the clean run's outputs. (Every other step runs in the analyze process itself, as the
    review does.) One copy of the station session goes through both kills: the second run redoes the
    keypoints2d the first left unfinished and is killed after it, so both kills cost one analysis."""
    session = tmp_path / "s"
    shutil.copytree(station_session, session)
    cmd = [sys.executable, "-m", "asmcheck", "analyze", str(session), "--set", DETECTION]
    _kill_analyze(cmd, lambda proc: _workers(proc, 2, 300))  # keypoints2d runs its views in two or more spawned workers
    assert not (session / "analysis" / ".steps" / "keypoints2d.json").exists()  # killed before keypoints2d was done
    _kill_analyze(cmd, lambda proc: _step_started(session, "smooth", 300))  # the review runs after the last step with outputs
    assert not (session / "analysis" / "review.rrd").exists()  # killed before the review was in place
    rerun = subprocess.run(cmd, env=_env(), cwd=REPO, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    _assert_same_outputs(session, analysed_session.path)
    assert (session / "analysis" / "review.rrd").is_file()
