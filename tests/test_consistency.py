"""Recordings inconsistent with their calibration are refused by ``analyze`` and ``import``, in one line, writing nothing."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import av
import numpy as np
import pytest
from conftest import run_main, small_rig, write_session

from recorder.consistency import StreamFacts, check_cameras, check_depth_pixel_format, check_image_sizes, timing_problems
from recorder.errors import CalibrationError, SessionError
from recorder.rig import save_rig


def _asmcheck(*args: str | Path) -> subprocess.CompletedProcess[str]:
    """The console script's entry point on ``args``, in this process (``conftest.run_main``)."""
    return run_main(*args)


def _refused(result: subprocess.CompletedProcess[str], file: str, *words: str) -> str:
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("asmcheck: error: ") and file in lines[0], lines[0]
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


def _edit_calibration(session: Path, edit) -> None:
    path = session / "calibration.json"
    data = json.loads(path.read_text(encoding="utf-8"))
    edit(data)
    path.write_text(json.dumps(data), encoding="utf-8")


# --- analyze ---------------------------------------------------------------------------------


@pytest.fixture
def session(tmp_path: Path) -> Path:
    return write_session(tmp_path / "s", n_frames=4)


@pytest.mark.slow
def test_analyze_refuses_a_stream_without_camera(session: Path) -> None:
    _edit_calibration(session, lambda d: d.update(cameras=[c for c in d["cameras"] if c["name"] != "right"]))
    _refused(_asmcheck("analyze", session), "session.json", "stream 'right' has no camera in calibration.json")
    assert not (session / "analysis").exists()


@pytest.mark.slow
def test_analyze_refuses_a_camera_without_stream(session: Path) -> None:
    def add(data: dict) -> None:
        extra = dict(data["cameras"][1], name="top")
        data["cameras"].append(extra)

    _edit_calibration(session, add)
    _refused(_asmcheck("analyze", session), "calibration.json", "camera 'top' has no stream")
    assert not (session / "analysis").exists()


@pytest.mark.slow
def test_analyze_refuses_intrinsics_for_another_image_size(session: Path) -> None:
    def resize(data: dict) -> None:
        data["cameras"][0]["image_size"] = [1920, 1080]

    _edit_calibration(session, resize)
    _refused(_asmcheck("analyze", session), "session.json", "96x64", "1920x1080", "'kinect'")
    assert not (session / "analysis").exists()


# --- import ----------------------------------------------------------------------------------


def _video(path: Path, frames: int, fps: int = 30, size: tuple[int, int] = (64, 48), codec: str = "mjpeg", pix_fmt: str = "yuvj420p") -> Path:
    w, h = size
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=fps)
        s.width, s.height, s.pix_fmt = w, h, pix_fmt
        for i in range(frames):
            if pix_fmt.startswith("gray16"):
                frame = av.VideoFrame.from_ndarray(np.full((h, w), 1000 + i, np.uint16), format="gray16le")
            else:
                frame = av.VideoFrame.from_ndarray(np.full((h, w, 3), 10 * i % 250, np.uint8), format="bgr24")
            for p in s.encode(frame):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


@pytest.fixture
def rig_file(tmp_path: Path) -> Path:
    return save_rig(small_rig(64, 48), tmp_path / "rig.json")


def _import(tmp_path: Path, rig_file: Path, videos: list[Path], depth: Path | None = None) -> subprocess.CompletedProcess[str]:
    args: list[str | Path] = ["import", tmp_path / "out", "--calibration", rig_file]
    for v in videos:
        args += ["--video", v]
    if depth is not None:
        args += ["--depth", depth]
    return _asmcheck(*args)


def test_import_refuses_a_colour_video_as_depth(tmp_path: Path, rig_file: Path) -> None:
    videos = [_video(tmp_path / f"{n}.mkv", 6) for n in ("kinect", "left", "right")]
    depth = _video(tmp_path / "depth.mp4", 6, codec="mpeg4", pix_fmt="yuv420p")
    _refused(_import(tmp_path, rig_file, videos, depth), "depth.mp4", "yuv420p", "16-bit")
    assert not (tmp_path / "out").exists()


def test_import_refuses_videos_of_different_lengths(tmp_path: Path, rig_file: Path) -> None:
    videos = [_video(tmp_path / "kinect.mkv", 30), _video(tmp_path / "left.mkv", 30), _video(tmp_path / "right.mkv", 20)]
    _refused(_import(tmp_path, rig_file, videos), "right.mkv", "lasts", "sync tolerance")
    assert not (tmp_path / "out").exists()


def test_import_refuses_videos_of_different_frame_rates(tmp_path: Path, rig_file: Path) -> None:
    videos = [_video(tmp_path / "kinect.mkv", 30), _video(tmp_path / "left.mkv", 30, fps=15), _video(tmp_path / "right.mkv", 30)]
    _refused(_import(tmp_path, rig_file, videos), "left.mkv", "15 fps", "30 fps")
    assert not (tmp_path / "out").exists()


def test_import_accepts_a_consistent_take_with_16_bit_depth(tmp_path: Path, rig_file: Path) -> None:
    from recorder.importer import import_videos
    from recorder.session import open_session

    videos = [_video(tmp_path / f"{n}.mkv", 5) for n in ("kinect", "left", "right")]
    depth = _video(tmp_path / "depth.mkv", 5, codec="ffv1", pix_fmt="gray16le")
    session = open_session(import_videos(tmp_path / "out", videos, rig_file, depth))
    assert session.frame_count("kinect_depth") == 5
    assert session.read_frame("kinect_depth", 2)[0, 0] == 1002


# --- the pure checks -------------------------------------------------------------------------


def _facts(
    name: str, camera: str | None = None, kind: str = "colour", size: tuple[int, int] = (96, 64), fps: float = 30.0, duration: float = 2.0
) -> StreamFacts:
    return StreamFacts(name, kind, camera or name, size[0], size[1], fps, duration, Path("session.json"))


def _streams() -> list[StreamFacts]:
    return [_facts("kinect"), _facts("kinect_depth", "kinect", "depth"), _facts("left"), _facts("right")]


def test_check_cameras() -> None:
    rig = small_rig()
    check_cameras(_streams(), rig, Path("calibration.json"))
    with pytest.raises(SessionError, match=r"^session.json: stream 'top' has no camera in calibration.json"):
        check_cameras([*_streams(), _facts("top")], rig, Path("calibration.json"))
    with pytest.raises(CalibrationError, match=r"^calibration.json: camera 'left' has no stream"):
        check_cameras([s for s in _streams() if s.name != "left"], rig, Path("calibration.json"))
    only_depth = [s for s in _streams() if s.name != "kinect"]
    with pytest.raises(CalibrationError, match="camera 'kinect' has no stream"):
        check_cameras(only_depth, rig, Path("calibration.json"))


def test_check_image_sizes() -> None:
    rig = small_rig()
    check_image_sizes(_streams(), rig, Path("calibration.json"))
    with pytest.raises(SessionError, match="stream 'left' is 256x144 but camera 'left' is calibrated for 96x64"):
        check_image_sizes([*_streams()[:2], _facts("left", size=(256, 144))], rig, Path("calibration.json"))


def test_check_depth_pixel_format() -> None:
    check_depth_pixel_format(Path("d.mkv"), "gray16le")
    for bad in ("gray", "yuv420p", "bgr24"):
        with pytest.raises(SessionError, match=f"d.mkv: pixel format '{bad}'"):
            check_depth_pixel_format(Path("d.mkv"), bad)


def test_timing_problems_within_and_beyond_the_tolerance() -> None:
    assert timing_problems([_facts("a"), _facts("b", duration=2.01)], 0.5) == []  # 10 ms < half of 33 ms
    (late,) = timing_problems([_facts("a"), _facts("b", duration=2.1)], 0.5)
    assert "lasts 2.100 s" in late.message
    (slow,) = timing_problems([_facts("a"), _facts("b", fps=25.0)], 0.5)
    assert "25 fps" in slow.message
    assert timing_problems([_facts("a"), _facts("b", fps=29.99)], 0.5) == []  # drift 0.7 ms over 2 s
    assert timing_problems([], 0.5) == []
