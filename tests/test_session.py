from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, SCHEMA1, colour_frame, damage_segment, depth_frame, small_rig, small_streams, write_session

from recorder.config import load_procedure
from recorder.errors import SessionError
from recorder.session import StreamSpec, open_session, read_timestamps
from recorder.session_summary import session_summary
from recorder.session_writer import SessionWriter


def test_depth_round_trips_exactly(tmp_path: Path) -> None:
    path = write_session(tmp_path / "s", n_frames=23, segment_s=0.3)
    session = open_session(path)
    spec = session.streams["kinect_depth"].spec
    frames = list(session.frames("kinect_depth"))
    assert len(frames) == 23
    for i, frame in enumerate(frames):
        assert frame.dtype == np.uint16
        np.testing.assert_array_equal(frame, depth_frame(spec, i))
    np.testing.assert_array_equal(session.read_frame("kinect_depth", 17), depth_frame(spec, 17))


def test_colour_round_trip_and_metadata(session_dir: Path) -> None:
    session = open_session(session_dir)
    assert session.complete and session.status == "complete" and not session.problems
    assert list(session.streams) == ["kinect", "kinect_depth", "left", "right"]
    meta = json.loads((session_dir / "session.json").read_text())
    assert meta["schema_version"] == 2 and meta["streams"][0]["frames_written"] == 40
    spec = session.streams["left"].spec
    frames = list(session.frames("left", 5, 12))
    assert len(frames) == 7
    for i, frame in zip(range(5, 12), frames):
        assert frame.shape == (spec.height, spec.width, 3)
        assert abs(float(frame.mean()) - colour_frame(spec, i).mean()) < 2.0
    ts = session.timestamps("left")
    assert len(ts) == 40 and ts.device_valid.all()
    assert np.all(np.diff(ts.host_time_ns) == round(1e9 / 30))
    assert session.rig().names == ("kinect", "left", "right")
    assert session.procedure() == load_procedure()
    assert any("40 frames" in line for line in session_summary(session))


def test_refuses_to_overwrite(session_dir: Path) -> None:
    before = sorted(p.name for p in session_dir.rglob("*"))
    rig = small_rig()
    with pytest.raises(SessionError, match="already exists and is not empty"):
        SessionWriter.create(session_dir, rig, load_procedure(), small_streams(rig))
    assert sorted(p.name for p in session_dir.rglob("*")) == before


def test_write_rejects_bad_frames_and_clock(tmp_path: Path) -> None:
    rig = small_rig()
    streams = small_streams(rig)
    writer = SessionWriter.create(tmp_path / "s", rig, load_procedure(), streams)
    with pytest.raises(ValueError, match="expected a uint16 frame"):
        writer.write("kinect_depth", np.zeros((64, 96), np.float32), 1)
    writer.write("left", colour_frame(streams[2], 0), 100)
    with pytest.raises(ValueError, match="must increase"):
        writer.write("left", colour_frame(streams[2], 1), 100)
    writer.close()
    with pytest.raises(ValueError, match="codec for depth"):
        StreamSpec("d", "depth", "kinect", 8, 8, 30, codec="mjpeg")


def test_exception_marks_session_aborted(tmp_path: Path) -> None:
    rig = small_rig()
    streams = small_streams(rig)
    with pytest.raises(RuntimeError), SessionWriter.create(tmp_path / "s", rig, load_procedure(), streams) as writer:
        writer.write("left", colour_frame(streams[2], 0), 100)
        raise RuntimeError("camera unplugged")
    session = open_session(tmp_path / "s")
    assert session.status == "aborted" and not session.complete
    assert session.frame_count("left") == 1 and session.frame_count("right") == 0


def test_missing_stream_file_is_named(session_dir: Path) -> None:
    (session_dir / "streams" / "right-000001.mkv").unlink()
    with pytest.raises(SessionError, match=r"right-000001\.mkv: stream file missing \(stream 'right', frames 15\.\.29\)"):
        open_session(session_dir)


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda p: (p / "session.json").write_text('{"schema_version": 1, "status": '), "session.json: not valid JSON"),
        (lambda p: (p / "session.json").unlink(), "session.json: missing"),
        (lambda p: (p / "session.json").write_text('{"schema_version": 7, "status": "complete", "streams": []}'), "schema_version 7 is newer"),
        (lambda p: (p / "streams" / "left.ts.csv").unlink(), r"left\.ts\.csv: timestamp file missing"),
        (lambda p: (p / "calibration.json").unlink(), r"calibration\.json: missing from the session"),
    ],
)
def test_damaged_session_is_reported(session_dir: Path, damage, message: str) -> None:
    damage(session_dir)
    with pytest.raises(SessionError, match=message):
        open_session(session_dir)


@pytest.mark.parametrize("how", ["random", "truncated"])
@pytest.mark.parametrize("stream", ["left", "kinect_depth"])
def test_damaged_segment_is_named_or_read_past(session_dir: Path, stream: str, how: str) -> None:
    path = damage_segment(session_dir, stream, how)  # segment 1 holds frames 15..29 of 40
    session = open_session(session_dir)
    with pytest.raises(SessionError, match=rf"damaged segment \(.+\): frames \d+\.\.29 of stream '{stream}' unreadable") as info:
        list(session.frames(stream))
    assert info.value.path == path
    damaged = []
    read = [i for i, _ in session.readable_frames(stream, on_damage=damaged.append)]
    (damage,) = damaged
    assert (damage.path, damage.holds, damage.lost[1]) == (path, (15, 29), 29)
    assert damage.lost[0] == 15 if how == "random" else 15 < damage.lost[0] < 29
    assert read == [i for i in range(40) if not damage.lost[0] <= i <= 29]
    assert [i for i, _ in session.readable_frames(stream, 35)] == list(range(35, 40))


def test_truncated_timestamp_line_is_dropped(tmp_path: Path) -> None:
    path = tmp_path / "x.ts.csv"
    path.write_text("frame_index,host_time_ns,device_time_ns\n0,100,\n1,200,7\n2,30")
    ts = read_timestamps(path)
    assert len(ts) == 2 and ts.device_valid.tolist() == [False, True]
    path.write_text("frame_index,host_time_ns,device_time_ns\n0,100,\n1,abc,\n")
    with pytest.raises(SessionError, match="line 3"):
        read_timestamps(path)


_CHILD = textwrap.dedent(
    """
    import time
    from conftest import small_rig, small_streams, colour_frame, depth_frame
    from recorder.config import load_procedure
    from recorder.session_writer import SessionWriter
    rig = small_rig()
    streams = small_streams(rig)
    writer = SessionWriter.create({path!r}, rig, load_procedure(), streams, segment_s=0.5)
    i = 0
    while True:  # until killed
        for spec in streams:
            image = depth_frame(spec, i) if spec.kind == "depth" else colour_frame(spec, i)
            writer.write(spec.name, image, 10**9 + i * 33_333_333)
        i += 1
        print(i, flush=True)
        time.sleep(0.004)
    """
)


def test_sigkill_leaves_a_readable_incomplete_session(tmp_path: Path) -> None:
    path = tmp_path / "killed"
    code = _CHILD.format(path=str(path))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "tests"), str(REPO), os.environ.get("PYTHONPATH", "")])}  # the child imports conftest
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO, env=env)
    written = 0
    deadline = time.monotonic() + 60
    try:
        assert proc.stdout is not None
        while written < 52 and time.monotonic() < deadline:  # 3 closed segments of 15 frames and part of a 4th
            line = proc.stdout.readline()
            if not line:
                break
            written = int(line)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert written >= 52, "the writer did not get going"
    assert (path / "streams" / "left-000002.mkv").exists()

    session = open_session(path)
    assert not session.complete and session.status == "recording"
    assert any("did not finish" in p for p in session.problems)
    for name, info in session.streams.items():
        n = session.frame_count(name)
        assert 45 <= n <= written + 1, (name, n, written)
        frames = list(session.frames(name))
        assert len(frames) == n
        for i, frame in enumerate(frames):
            if info.spec.kind == "depth":
                np.testing.assert_array_equal(frame, depth_frame(info.spec, i))
            else:
                assert abs(float(frame.mean()) - colour_frame(info.spec, i).mean()) < 2.0


_KILLED_WRITER = textwrap.dedent(
    """
    import os, sys
    import numpy as np
    from recorder.video import SegmentedVideoWriter, VideoFormat
    codec, n = sys.argv[2], int(sys.argv[3])
    fmt = VideoFormat(64, 48, 30.0, codec)
    writer = SegmentedVideoWriter(sys.argv[1], "s", fmt, 100)
    for i in range(n):
        writer.write(np.full(fmt.frame_shape, 10 * i, fmt.frame_dtype))
    os._exit(0)  # as a kill: nothing closed or flushed
    """
)


@pytest.mark.parametrize("codec", ["mjpeg", "h264", "ffv1"])
def test_a_killed_writer_loses_only_its_newest_frame(tmp_path: Path, codec: str) -> None:
    """Frames of under a kilobyte (Matroska's default keeps a cluster in memory until it holds 4 KiB, H.264's
    encoder a dozen frames): all but the newest of 12 are in the open segment, each the frame written."""
    from recorder.video import VideoFormat, decode_segment

    subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(tmp_path), codec, "12"], cwd=REPO, check=True, timeout=60)
    (part,) = tmp_path.glob("s-000000.mkv.part")
    frames = list(decode_segment(part, VideoFormat(64, 48, 30.0, codec), tolerant=True))
    assert len(frames) == 11
    assert [round(float(f.mean()) / 10) for f in frames] == list(range(11))


def test_jpeg_pictures_are_muxed_as_they_came(tmp_path: Path) -> None:
    import cv2

    from recorder.video import SegmentedVideoWriter, VideoFormat, decode_segment, read_packets

    fmt = VideoFormat(64, 48, 30.0, "mjpeg")
    pictures = [cv2.imencode(".jpg", np.full((48, 64, 3), 40 * i, np.uint8))[1].tobytes() for i in range(5)]
    writer = SegmentedVideoWriter(tmp_path, "c", fmt, 3)
    for data in pictures:
        writer.write(data)
    writer.close()
    assert list(read_packets(tmp_path, "c", 3, 5, 0, 5)) == pictures
    frames = [*decode_segment(tmp_path / "c-000000.mkv", fmt), *decode_segment(tmp_path / "c-000001.mkv", fmt)]
    assert [int(f.mean()) for f in frames] == [0, 40, 80, 120, 160]
    with pytest.raises(ValueError, match=r"expected a 64x48 picture, got 32x32"):
        writer.write(cv2.imencode(".jpg", np.zeros((32, 32, 3), np.uint8))[1].tobytes())
    with pytest.raises(ValueError, match="not a JPEG picture"):
        writer.write(b"\x00\x01garbage")
    with pytest.raises(ValueError, match="only into an MJPEG stream"):
        SegmentedVideoWriter(tmp_path, "d", VideoFormat(64, 48, 30.0, "ffv1"), 3).write(pictures[0])


def test_only_the_frames_asked_for_are_decoded(session_dir: Path) -> None:
    session = open_session(session_dir)
    want = [3, 4, 17, 39]
    got = dict(session.readable_frames_at("kinect_depth", want))
    assert sorted(got) == want
    for i in want:
        np.testing.assert_array_equal(got[i], session.read_frame("kinect_depth", i))


def test_depth_streams_say_their_geometry(session_dir: Path) -> None:
    session = open_session(session_dir)
    spec = session.streams["kinect_depth"].spec
    assert spec.geometry == "depth_camera" and (spec.width, spec.height) == (48, 36)
    cam = session.depth_camera("kinect_depth")
    assert cam.kind == "depth" and cam.image_size == (48, 36) and np.allclose(cam.t, [0.032, 0.0, 0.0])
    meta = json.loads((session_dir / "session.json").read_text())
    del next(e for e in meta["streams"] if e["name"] == "kinect_depth")["geometry"]
    (session_dir / "session.json").write_text(json.dumps(meta))
    with pytest.raises(SessionError, match=r"streams\[1\]: missing key 'geometry'"):
        open_session(session_dir)


def test_a_schema_1_session_reads_with_its_depth_registered() -> None:
    session = open_session(SCHEMA1)
    assert session.meta["schema_version"] == 1 and session.complete
    spec = session.streams["kinect_depth"].spec
    colour = session.rig()["kinect"]
    assert spec.geometry == "registered" and colour.depth is None and (spec.width, spec.height) == colour.image_size
    cam = session.depth_camera("kinect_depth")
    assert cam.image_size == colour.image_size
    for a in ("K", "dist", "R", "t"):
        np.testing.assert_array_equal(getattr(cam, a), getattr(colour, a))
    depth = session.read_frame("kinect_depth", 5)
    assert depth.dtype == np.uint16 and depth.shape == (colour.height, colour.width) and (depth > 0).mean() > 0.5
