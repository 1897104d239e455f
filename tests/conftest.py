"""Shared test helpers and fixtures.

Helpers: a small rig and small synthetic sessions (fast to write and read), damaged segments and
model bundles, and the ``asmcheck`` command line in a real process. Fixtures, built once per test run
and shared by every test file: the simulated station session (and its analysis), the simulated
chessboard captures, two tiny sessions with the stage models trained on them, and an in-process runner
for the ``asmcheck`` command line.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from recorder.config import load_procedure
from recorder.rig import Camera, Rig, look_at, with_depth_camera
from recorder.session import StreamSpec, default_streams
from recorder.session_writer import SessionWriter

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("ASMCHECK_SHARED_DATA", REPO.parent / "shared" / "data"))  # real recordings and data sets

os.environ.setdefault("YOLO_OFFLINE", "1")


def _have_hand_model() -> bool:
    from analysis.hands.hand_model import resolve
    from recorder.errors import AsmcheckError

    try:
        resolve()
    except AsmcheckError:
        return False
    return True


HAVE_HAND_MODEL = _have_hand_model()
needs_hand_model = pytest.mark.skipif(not HAVE_HAND_MODEL, reason="MediaPipe hand model not provisioned (run `make setup`)")


def small_rig(width: int = 96, height: int = 64) -> Rig:
    """A three-camera rig with tiny images, for fast session tests; the Kinect's depth camera has its own size."""
    f = 0.55 * width
    K = [[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]
    kinect = Camera("kinect", "rgbd", width, height, K, [0.05, -0.02, 0.0, 0.0, 0.0], np.eye(3), np.zeros(3))
    dw, dh = width // 2, height // 2 + 4
    dK = [[0.4 * width, 0, dw / 2], [0, 0.4 * width, dh / 2], [0, 0, 1]]
    cams = [with_depth_camera(kinect, dw, dh, dK, np.zeros(5), look_at([0, 0, 0], [0.0, 0.1, 1.0], [0, 1, 0])[0], [0.032, 0.0, 0.0])]
    for name, x in (("left", -0.5), ("right", 0.5)):
        R, t = look_at([x, 0.0, 0.4], [0.0, 0.0, 0.8], [0.0, 0.0, 1.0])
        cams.append(Camera(name, "rgb", width, height, K, [0.0, 0.0, 0.0, 0.0], R, t))
    return Rig(tuple(cams), "kinect", source="tests")


def small_streams(rig: Rig, fps: float = 30.0) -> list[StreamSpec]:
    return list(default_streams(rig, fps))


def colour_frame(spec: StreamSpec, index: int) -> np.ndarray:
    """A flat colour frame whose grey level encodes the frame index (survives MJPEG)."""
    return np.full((spec.height, spec.width, 3), (index * 10) % 250, np.uint8)


def depth_frame(spec: StreamSpec, index: int, rng: np.random.Generator | None = None) -> np.ndarray:
    """A depth frame with every uint16 edge case: 0 (invalid), 65535 and random values."""
    rng = np.random.default_rng(index) if rng is None else rng
    d = rng.integers(0, 65536, (spec.height, spec.width), dtype=np.uint16)
    d[0, 0], d[0, 1], d[0, 2] = 0, 65535, index
    return d


def write_session(path: Path, n_frames: int = 40, fps: float = 30.0, segment_s: float = 0.5, rig: Rig | None = None) -> Path:
    """Write a complete small session with every stream at ``fps``."""
    rig = small_rig() if rig is None else rig
    streams = small_streams(rig, fps)
    period = round(1e9 / fps)
    with SessionWriter.create(path, rig, load_procedure(), streams, station="test", segment_s=segment_s) as writer:
        for i in range(n_frames):
            for spec in streams:
                image = depth_frame(spec, i) if spec.kind == "depth" else colour_frame(spec, i)
                writer.write(spec.name, image, 10**9 + i * period, 5 * 10**8 + i * period)
    return path


def write_actions(session: Path, cuts: list[int], flags: tuple[str, ...] = ()) -> list[dict]:
    """Give an analysed session an ``analysis/actions.json``: action k from frame set ``cuts[k - 1]`` to
    ``cuts[k]`` (as many of the default procedure's five actions as the cuts allow), with these flags."""
    acts = [
        {"action": k, "name": f"action {k}", "start_set": cuts[k - 1], "end_set": cuts[k], "start_ns": 0, "end_ns": 0, "flags": []} for k in range(1, len(cuts))
    ]
    missing = list(range(len(cuts), 6))
    (session / "analysis" / "actions.json").write_text(json.dumps({"actions": acts, "missing": missing, "flags": list(flags)}))
    return acts


def damage_segment(session: Path, stream: str, how: str, index: int = 1) -> Path:
    """Damage segment ``index`` of a stream in place: ``random`` replaces its bytes by as many random
    ones, ``truncated`` cuts it to half its size. Returns the segment file."""
    path = session / "streams" / f"{stream}-{index:06d}.mkv"
    data = path.read_bytes()
    path.write_bytes(np.random.default_rng(0).bytes(len(data)) if how == "random" else data[: len(data) // 2])
    return path


def foreign_hand_model(folder: Path) -> Path:
    """A ``.task`` that passes the bundle check (a zip with both model files) but that MediaPipe cannot
    load (the files are random bytes): a user error only the worker processes that load it meet."""
    path = folder / "foreign.task"
    with zipfile.ZipFile(path, "w") as zf:
        for name in ("hand_detector.tflite", "hand_landmarks_detector.tflite"):
            zf.writestr(name, np.random.default_rng(1).bytes(1000))
    return path


def run_cli(*args: str | Path, cwd: Path = REPO) -> subprocess.CompletedProcess:
    """``python -m asmcheck ARGS`` in a real process (the console script's exit codes and stderr)."""
    env = {**os.environ, "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-m", "asmcheck", *map(str, args)], capture_output=True, text=True, cwd=cwd, env=env, timeout=300)


def run_main(*args: str | Path) -> subprocess.CompletedProcess:
    """The console script's entry point :func:`asmcheck.cli.main` run in this process on ``ARGS``, with its
    stdout, stderr and log records (at WARNING, in the CLI's format) captured, and its exit code: the same
    result as :func:`run_cli` without a new interpreter's start-up. Not thread-safe (it swaps ``sys.argv``
    and the standard streams)."""
    import contextlib
    import io
    import logging

    from asmcheck import cli

    cli._state["debug"] = False
    out, err = io.StringIO(), io.StringIO()
    handler = logging.StreamHandler(err)
    handler.setLevel(logging.WARNING)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    argv = sys.argv
    sys.argv = ["asmcheck", *map(str, args)]
    root.addHandler(handler)
    code = 0
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            cli.main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 0 if exc.code is None else 1
    except BaseException:  # an escaped exception: a traceback, as the console script would print
        import traceback

        err.write(traceback.format_exc())
        code = 1
    finally:
        root.removeHandler(handler)
        sys.argv = argv
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


def assert_one_line_error(result: subprocess.CompletedProcess, *needles: str) -> None:
    """Exit code 2, no traceback, and one line on stderr besides warnings and progress bars, holding ``needles``."""
    assert result.returncode == 2, (result.stdout, result.stderr)
    lines = [ln for ln in result.stderr.splitlines() if ln.strip() and not ln.startswith("WARNING") and "━" not in ln]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.fixture
def session_dir(tmp_path: Path) -> Path:
    return write_session(tmp_path / "session")


# --- simulated data, one of each per test run ---------------------------------------------------

SCHEMA1 = REPO / "tests" / "data" / "schema1_session"  # written by the simulator of the code before depth had its own camera (tests/data/README.md)
DETECTION = "settings.keypoints.detection_confidence=0.5"  # the simulator's rendered hands are found at 0.5
# for tests of the template's bookkeeping on actions cut at fixed frame sets, wherever the hand was found;
# the hand-share rule itself: tests/test_templates.py::test_an_action_with_too_little_hand_is_refused
ANY_HAND_SHARE = "settings.score.min_hand_share=0"


@pytest.fixture(scope="session")
def station_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The simulated station session every test that reads one shares: seed 4, operator 0, no deviation,
    the default procedure and rig at 0.35 of their resolution, 5 fps with 5 % of the frames dropped (about
    24 s, some 115 frames per camera). Read it; copy it (``shutil.copytree``) before writing into it."""
    from recorder.sim.station import SimOptions, simulate_session

    return simulate_session(tmp_path_factory.mktemp("station") / "s", SimOptions(seed=4, scale=0.35, fps=5.0, drop_rate=0.05)).path


@dataclass(frozen=True)
class AnalysedSession:
    """A copy of the station session after ``run_pipeline`` with the default steps."""

    path: Path
    outcomes: list  # the StepOutcome of each step of that first run


@pytest.fixture(scope="session")
def analysed_session(station_session: Path, tmp_path_factory: pytest.TempPathFactory) -> AnalysedSession:
    """The station session analysed by the default steps with ``DETECTION`` (needs the MediaPipe hand
    model): keypoints, depth, fusion and smoothing run; without stage models the stage, action, score
    and verdict steps skip. Read it; copy it before writing (a copy keeps its steps up to date)."""
    from analysis.pipeline.runner import run_pipeline

    path = tmp_path_factory.mktemp("analysed") / "s"
    shutil.copytree(station_session, path)
    return AnalysedSession(path, run_pipeline(path, overrides=[DETECTION]))


@pytest.fixture(scope="session")
def calibration_boards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Simulated chessboard captures of the default rig at half resolution: 14 captures (per camera 14
    intrinsics images and 14 synchronised poses), seed 3, 10 % of the images blurred; ``truth.json`` and
    ``true_rig.json`` beside them."""
    from recorder.sim.calibration import simulate_calibration

    out = tmp_path_factory.mktemp("boards") / "sim"
    simulate_calibration(out, (9, 6), 25.0, captures=14, seed=3, scale=0.5, blurred_fraction=0.1)
    return out


# --- tiny stage models, trained once per test run -----------------------------------------------

TINY_TRAINING = {"imgsz": 64, "stride": 2, "batch": 16}  # 64 px crops of every 2nd labelled frame, batches of 16


@pytest.fixture(scope="session")
def tiny_sessions(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two tiny simulated sessions for stage models (seeds 30 and 31, operators 0 and 1, 0.2 of the
    default resolution, 2 fps): the first trains, the second validates. Read them; copy one
    (``shutil.copytree``) before writing into it."""
    from recorder.sim.station import SimOptions, simulate_session

    root = tmp_path_factory.mktemp("stages")
    return [simulate_session(root / f"s{i}", SimOptions(seed=30 + i, operator=i, scale=0.2, fps=2.0)).path for i in range(2)]


@dataclass(frozen=True)
class TrainedModels:
    """A stage model folder trained on ``tiny_sessions``."""

    path: Path
    manifest: dict  # what ``train_stage_models`` returned


@pytest.fixture(scope="session")
def tiny_single_model(tiny_sessions: list[Path], tmp_path_factory: pytest.TempPathFactory) -> TrainedModels:
    """A single classifier of the six stages trained offline on ``tiny_sessions``: 1 epoch, ``TINY_TRAINING``,
    seed 0. Read it; never write into its folder."""
    from analysis.stages.training import train_stage_models

    out = tmp_path_factory.mktemp("stage_models") / "single"
    return TrainedModels(out, train_stage_models(tiny_sessions, out, load_procedure(), mode="single", epochs=1, **TINY_TRAINING))


@pytest.fixture(scope="session")
def tiny_group_model(tiny_sessions: list[Path], tiny_single_model: TrainedModels, tmp_path_factory: pytest.TempPathFactory) -> TrainedModels:
    """A group (one cell per stage, each over its neighbours) started from ``tiny_single_model``: 1 epoch
    per cell, ``TINY_TRAINING``, the other stages' images as well (``cell_images="all"``). Read it; never
    write into its folder."""
    from analysis.stages.training import train_stage_models

    out = tmp_path_factory.mktemp("stage_models") / "group"
    manifest = train_stage_models(
        tiny_sessions, out, load_procedure(), mode="group", base_model=tiny_single_model.path, cell_epochs=1, cell_images="all", **TINY_TRAINING
    )
    return TrainedModels(out, manifest)


# --- the command line ---------------------------------------------------------------------------


@pytest.fixture(scope="session")
def cli() -> Callable[..., object]:
    """Run an ``asmcheck`` command line in this process: ``cli("info", path)`` returns typer's ``Result``
    (``exit_code``, ``stdout``, ``stderr``, ``exception``). A user error comes back as the raised
    ``AsmcheckError`` in ``result.exception``; how the console script turns it into exit code 2 and one
    line is the CLI edge's, tested with real processes in test_cli.py."""
    from typer.testing import CliRunner

    from asmcheck.cli import app

    runner = CliRunner()

    def invoke(*args: str | Path):
        return runner.invoke(app, [str(a) for a in args])

    return invoke
