"""Shared test helpers: a small rig and small synthetic sessions (fast to write and read)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from recorder.config import load_procedure
from recorder.rig import Camera, Rig, look_at
from recorder.session import StreamSpec
from recorder.session_writer import SessionWriter

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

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
    """A three-camera rig with tiny images, for fast session tests."""
    f = 0.55 * width
    K = [[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]
    cams = [Camera("kinect", "rgbd", width, height, K, [0.05, -0.02, 0.0, 0.0, 0.0], np.eye(3), np.zeros(3))]
    for name, x in (("left", -0.5), ("right", 0.5)):
        R, t = look_at([x, 0.0, 0.4], [0.0, 0.0, 0.8], [0.0, 0.0, 1.0])
        cams.append(Camera(name, "rgb", width, height, K, [0.0, 0.0, 0.0, 0.0], R, t))
    return Rig(tuple(cams), "kinect", source="tests")


def small_streams(rig: Rig, fps: float = 30.0) -> list[StreamSpec]:
    out = []
    for cam in rig:
        out.append(StreamSpec(cam.name, "colour", cam.name, cam.width, cam.height, fps))
        if cam.kind == "rgbd":
            out.append(StreamSpec(f"{cam.name}_depth", "depth", cam.name, cam.width, cam.height, fps))
    return out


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


@pytest.fixture
def session_dir(tmp_path: Path) -> Path:
    return write_session(tmp_path / "session")
