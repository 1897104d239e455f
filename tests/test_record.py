"""The recorder: sources (sim, replay, Kinect and webcam stand-ins), writers, faults, signals and the record command."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import namedtuple
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, depth_frame, small_rig, write_session
from device_fakes import KinectDevice, WebcamDevice, make_cv2, make_pyk4a

from recorder.capture import Recorder
from recorder.config import load_procedure
from recorder.errors import AsmcheckError, SessionError
from recorder.guidance import ASSEMBLY_COMPLETE, RECORDING_INITIATED
from recorder.jpeg import decode_jpeg, jpeg_size
from recorder.record_options import RecorderError, RecordOptions
from recorder.rig import Camera, Rig
from recorder.session import open_session
from recorder.session_writer import SessionWriter
from recorder.sources.base import SourceError, SourceTimeout
from recorder.sources.build import build_sources
from recorder.sources.kinect import KinectSource
from recorder.sources.replay import ReplaySource
from recorder.sources.sim import SimClock
from recorder.sources.webcam import WebcamSource

ASMCHECK = [sys.executable, "-m", "asmcheck"]
NS = 1_000_000_000
Usage = namedtuple("Usage", "total used free")


def kinect_rig() -> Rig:
    """Kinect colour at 720p (a real Kinect resolution) and two tiny webcams."""
    small = small_rig()
    K = np.array([[600.0, 0, 640], [0, 600.0, 360], [0, 0, 1]])
    kinect = Camera("kinect", "rgbd", 1280, 720, K, np.zeros(5), np.eye(3), np.zeros(3))
    return Rig((kinect, small["left"], small["right"]), "kinect", source="tests")


def events(path: Path) -> list[dict]:
    return [json.loads(line) for line in (path / "events.jsonl").read_text().splitlines()]


def quick(**kw) -> RecordOptions:
    base = {"min_free_mb": 1.0, "stall_s": 1.0, "tap_fps": 10.0}
    base.update(kw)
    return RecordOptions(**base)


# --- sources ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_sim_source_records_a_complete_session(tmp_path: Path, cli) -> None:
    out, duration_s = tmp_path / "sim", 3
    cmd = [*ASMCHECK, "record", str(out), "--source", "sim", "--duration", str(duration_s), "--no-guidance"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    info = cli("info", out)
    assert info.exit_code == 0 and "status    complete" in info.stdout
    session = open_session(out)
    assert set(session.streams) == {"kinect", "kinect_depth", "left", "right"}
    meta = json.loads((out / "session.json").read_text())
    for spec in meta["streams"]:  # the renderer's speed (the CPU's load) sets how many frames are written
        assert session.frame_count(spec["name"]) == spec["frames_written"] >= 2, spec
        ts = session.timestamps(spec["name"])
        times = ts.device_time_ns if ts.device_valid.all() else ts.host_time_ns
        periods = round(int(times[-1] - times[0]) * spec["fps"] / NS) + 1  # every period from the stream's first frame to its last
        assert abs(spec["frames_written"] + spec["frames_dropped"] + spec["frames_missed"] - periods) <= 2, (periods, spec)  # written, dropped or missed
        assert (int(ts.host_time_ns[-1]) - int(ts.host_time_ns[0])) / NS < duration_s + 0.5, spec  # and none came after the duration
    kinect = next(s for s in meta["streams"] if s["name"] == "kinect")
    assert kinect["clock"]["pairs"] == kinect["frames_written"]
    assert meta["stop_reason"] == "duration reached"
    kinds = [e["kind"] for e in events(out)]
    assert kinds[0] == "start" and kinds[-1] == "stop" and "prompt" not in kinds


def test_replay_keeps_frames_timing_and_device_clock(tmp_path: Path) -> None:
    original = open_session(write_session(tmp_path / "orig", n_frames=45))
    clock = SimClock()
    sources = [ReplaySource(original, cam, clock) for cam in ("kinect", "left", "right")]
    Recorder(tmp_path / "replayed", sources, original.rig(), original.procedure(), quick(), guide=False).run()
    replayed = open_session(tmp_path / "replayed")
    assert replayed.complete
    meta = json.loads((tmp_path / "replayed" / "session.json").read_text())
    assert meta["stop_reason"] == "end of the sources" and meta["failed_streams"] == []
    for name, info in original.streams.items():
        assert replayed.frame_count(name) == 45
        a, b = original.timestamps(name), replayed.timestamps(name)
        # relative timing kept to within scheduling jitter (the Kinect's clock map settles over its
        # first frames, as its lower envelope finds the smallest latency); device times passed through unchanged
        skip = 5 if info.spec.camera == "kinect" else 0
        err = np.abs(np.diff(b.host_time_ns) - np.diff(a.host_time_ns))[skip:]
        assert np.median(err) < 2e6 and err.max() < 100e6, (name, np.median(err), err.max())
        np.testing.assert_array_equal(b.device_time_ns, a.device_time_ns)
        if info.spec.kind == "depth":
            for i, frame in enumerate(replayed.frames(name)):
                np.testing.assert_array_equal(frame, depth_frame(info.spec, i))


def test_replay_delivers_pictures_and_depth_as_the_devices_do(tmp_path: Path) -> None:
    original = open_session(write_session(tmp_path / "orig", n_frames=4))
    source = ReplaySource(original, "kinect", SimClock())
    source.open()
    frames = {f.stream: f.image for f in source.read(1.0)}
    assert frames["kinect"] == next(original.packets("kinect"))  # the stored JPEG picture, undecoded
    assert frames["kinect_depth"].shape == (original.streams["kinect_depth"].spec.height, original.streams["kinect_depth"].spec.width)
    source.close()
    decoded = ReplaySource(original, "kinect", SimClock(), decoded_colour=True)
    decoded.open()
    assert decoded.read(1.0)[0].image.shape == (64, 96, 3)
    decoded.close()


def test_replay_loop_runs_past_the_end(tmp_path: Path) -> None:
    original = open_session(write_session(tmp_path / "orig", n_frames=15))
    clock = SimClock()
    sources = [ReplaySource(original, cam, clock, preload_s=0.5) for cam in ("kinect", "left", "right")]
    Recorder(tmp_path / "looped", sources, original.rig(), original.procedure(), quick(duration_s=1.5), guide=False).run()
    looped = open_session(tmp_path / "looped")
    assert looped.complete
    assert looped.frame_count("left") > 30  # 1.5 s at 30 fps from a 0.5 s loop
    assert np.all(np.diff(looped.timestamps("kinect").device_time_ns) > 0)


def test_kinect_source_with_the_pyk4a_stand_in(tmp_path: Path) -> None:
    device = KinectDevice(drift_ppm=300.0)
    sdk = make_pyk4a([device])
    rig = kinect_rig()
    source = KinectSource("kinect", 0, 30, resolution="720P", sdk=sdk)
    Recorder(tmp_path / "k", [source], rig, load_procedure(), quick(duration_s=1.5), guide=False).run()
    session = open_session(tmp_path / "k")
    assert session.complete
    n = session.frame_count("kinect")
    assert n >= 30 and session.frame_count("kinect_depth") == n
    colour = next(session.frames("kinect"))
    assert colour.shape == (720, 1280, 3)
    assert abs(int(colour[..., 0].mean()) - 200) < 4 and abs(int(colour[..., 2].mean()) - 30) < 4  # BGR, not RGB
    # the device's JPEG pictures are stored as they came: byte for byte
    capture = make_pyk4a([KinectDevice()]).PyK4A(sdk.Config(color_resolution=sdk.ColorResolution.RES_720P, color_format=sdk.ImageFormat.COLOR_MJPG))
    capture.start()
    assert next(session.packets("kinect")) == capture.get_capture().color.tobytes()
    # depth as the depth camera delivers it (NFOV unbinned), with the factory calibration in the session's rig
    depth = next(session.frames("kinect_depth"))
    np.testing.assert_array_equal(depth, device.depth(0, (576, 640)))
    assert session.streams["kinect_depth"].spec.geometry == "depth_camera"
    cam = session.depth_camera("kinect_depth")
    calibration = capture.calibration
    np.testing.assert_allclose(cam.K, calibration.get_camera_matrix(sdk.CalibrationType.DEPTH))
    R, t = calibration.get_extrinsic_parameters(sdk.CalibrationType.COLOR, sdk.CalibrationType.DEPTH)
    np.testing.assert_allclose(cam.R, R @ session.rig()["kinect"].R)
    np.testing.assert_allclose(cam.t, t.ravel(), atol=1e-12)  # the Kinect colour camera is the world frame
    ts = session.timestamps("kinect")
    assert np.all(ts.device_valid) and ts.device_time_ns[0] == (device.device_offset_us + round(NS / 30 / 1000 * (1 - 300e-6))) * 1000
    assert (tmp_path / "k" / "devices" / "kinect.factory_calibration.json").is_file()
    meta = json.loads((tmp_path / "k" / "session.json").read_text())
    assert meta["streams"][0]["clock"]["pairs"] == n


def test_missing_kinect_is_an_error_before_anything_is_written(tmp_path: Path) -> None:
    source = KinectSource("kinect", 0, 30, resolution="720P", sdk=make_pyk4a([]))
    with pytest.raises(SourceError, match="no Azure Kinect"):
        Recorder(tmp_path / "none", [source], kinect_rig(), load_procedure(), quick(), guide=False).run()
    assert not (tmp_path / "none").exists()


def test_missing_webcam_at_start_closes_the_others_and_writes_nothing(tmp_path: Path) -> None:
    kinect = KinectSource("kinect", 0, 30, resolution="720P", sdk=make_pyk4a([KinectDevice()]))
    cv = make_cv2({0: WebcamDevice()})
    sources = [kinect, WebcamSource("left", 0, 96, 64, cv=cv), WebcamSource("right", 1, 96, 64, cv=cv)]
    with pytest.raises(SourceError, match=r"webcam 1 \(right\) could not be opened"):
        Recorder(tmp_path / "none", sources, kinect_rig(), load_procedure(), quick(), guide=False).run()
    assert not (tmp_path / "none").exists()
    assert kinect._k4a is None  # the Kinect that did open was released


def test_webcam_settings_and_size_check() -> None:
    cv = make_cv2({0: WebcamDevice()})
    cam = WebcamSource("left", 0, 1024, 576, exposure=100, focus=10, cv=cv)
    specs = cam.open()
    assert specs[0].width == 1024 and specs[0].height == 576
    assert cam.settings_applied["manual exposure"] and cam.settings_applied["fourcc MJPG"]
    assert not cam.settings_applied["focus"]  # this camera has no focus control: reported, not fatal
    frames = cam.read(0.5)
    assert isinstance(frames[0].image, bytes) and frames[0].device_time_ns is None  # the camera's JPEG picture, as it came
    assert jpeg_size(frames[0].image) == (1024, 576) and decode_jpeg(frames[0].image).shape == (576, 1024, 3)
    cam.close()
    plain = WebcamSource("left", 0, 1024, 576, cv=make_cv2({0: WebcamDevice(mjpeg=False)}))
    plain.open()
    assert not plain.packets and plain.read(0.5)[0].image.shape == (576, 1024, 3)  # no MJPEG mode: BGR, encoded at the station
    plain.close()
    with pytest.raises(SourceError, match="gives 640x480, the rig calibration needs 1920x1080"):
        WebcamSource("left", 0, 1920, 1080, cv=cv).open()


def test_unplugged_webcam_is_reported_and_the_others_go_on(tmp_path: Path, cli) -> None:
    cv = make_cv2({0: WebcamDevice(), 1: WebcamDevice(unplug_after=15)})
    sources = [
        KinectSource("kinect", 0, 30, resolution="720P", sdk=make_pyk4a([KinectDevice()])),
        WebcamSource("left", 0, 96, 64, cv=cv),
        WebcamSource("right", 1, 96, 64, cv=cv),
    ]
    Recorder(tmp_path / "u", sources, kinect_rig(), load_procedure(), quick(duration_s=2.0), guide=False).run()
    session = open_session(tmp_path / "u")
    assert session.complete
    assert session.frame_count("right") == 15
    assert session.frame_count("left") > 45 and session.frame_count("kinect") > 45
    meta = json.loads((tmp_path / "u" / "session.json").read_text())
    assert [f["stream"] for f in meta["failed_streams"]] == ["right"]
    last_right = session.timestamps("right").host_time_ns[-1]
    assert session.timestamps("left").host_time_ns[-1] - last_right > 1.0 * NS  # the gap: right ends, left goes on
    faults = [e for e in events(tmp_path / "u") if e["kind"] == "fault"]
    assert faults and faults[0]["source"] == "right" and "stopped delivering" in faults[0]["text"]
    info = cli("info", tmp_path / "u")
    assert info.exit_code == 0 and "FAILED: webcam 1 (right) stopped delivering frames" in info.stdout


@pytest.mark.slow
def test_stalled_webcam_is_reported_then_cleared(tmp_path: Path) -> None:
    cv = make_cv2({0: WebcamDevice(stall_after=10, stall_s=1.6)})
    Recorder(tmp_path / "s", [WebcamSource("left", 0, 96, 64, cv=cv)], small_rig(), load_procedure(), quick(duration_s=3.0), guide=False).run()
    kinds = [(e["kind"], e.get("source")) for e in events(tmp_path / "s")]
    assert ("fault", "left") in kinds and ("fault_cleared", "left") in kinds
    meta = json.loads((tmp_path / "s" / "session.json").read_text())
    left = meta["streams"][0]
    assert left["gaps"] >= 1 and left["frames_missed"] >= 40  # 1.6 s without frames at 30 fps


def test_slow_writer_drops_frames_of_its_stream_only(tmp_path: Path, monkeypatch) -> None:
    real_write = SessionWriter.write

    def slow_write(self, stream, image, host_time_ns, device_time_ns=None):
        if stream == "left":
            time.sleep(0.1)  # a disk that takes 100 ms per frame of this stream
        return real_write(self, stream, image, host_time_ns, device_time_ns)

    monkeypatch.setattr(SessionWriter, "write", slow_write)
    cv = make_cv2({0: WebcamDevice(), 1: WebcamDevice()})
    sources = [WebcamSource("left", 0, 96, 64, cv=cv), WebcamSource("right", 1, 96, 64, cv=cv)]
    Recorder(tmp_path / "d", sources, small_rig(), load_procedure(), quick(duration_s=2.0, queue_s=0.2), guide=False).run()
    meta = json.loads((tmp_path / "d" / "session.json").read_text())
    by = {s["name"]: s for s in meta["streams"]}
    assert by["left"]["frames_dropped"] > 20 and by["left"]["queue_high_water"] == by["left"]["queue_size"]
    assert by["right"]["frames_dropped"] == 0 and by["right"]["frames_written"] >= 45
    assert open_session(tmp_path / "d").complete


def test_low_disk_refuses_to_start(tmp_path: Path) -> None:
    cv = make_cv2({0: WebcamDevice()})
    rec = Recorder(tmp_path / "n", [WebcamSource("left", 0, 96, 64, cv=cv)], small_rig(), load_procedure(), quick(min_free_mb=500), guide=False,
                   disk_usage=lambda p: Usage(10**9, 10**9 - 100 * 10**6, 100 * 10**6))  # fmt: skip
    with pytest.raises(RecorderError, match="only 100 MB free"):
        rec.run()
    assert not (tmp_path / "n").exists()


def test_disk_filling_up_stops_cleanly(tmp_path: Path, cli) -> None:
    t0 = time.monotonic()

    def filling(path):
        free = 2000 * 10**6 if time.monotonic() - t0 < 1.0 else 300 * 10**6
        return Usage(10**10, 10**10 - free, free)

    cv = make_cv2({0: WebcamDevice()})
    Recorder(tmp_path / "f", [WebcamSource("left", 0, 96, 64, cv=cv)], small_rig(), load_procedure(), quick(min_free_mb=500, duration_s=10), guide=False,
             disk_usage=filling).run()  # fmt: skip
    session = open_session(tmp_path / "f")
    assert session.status == "aborted" and not session.complete
    meta = json.loads((tmp_path / "f" / "session.json").read_text())
    assert meta["stop_reason"] == "disk low"
    assert 20 <= session.frame_count("left") <= 75  # about 1 s of frames, all readable
    assert len(list(session.frames("left"))) == session.frame_count("left")
    assert any(e["kind"] == "fault" and "disk almost full" in e["text"] for e in events(tmp_path / "f"))
    info = cli("info", tmp_path / "f")
    assert info.exit_code == 1 and "status    aborted" in info.stdout


def test_keys_drive_the_prompts(tmp_path: Path) -> None:
    cv = make_cv2({0: WebcamDevice()})
    proc = load_procedure()
    rec = Recorder(tmp_path / "g", [WebcamSource("left", 0, 96, 64, cv=cv)], small_rig(), proc, quick(stop_delay_s=0.6), guide=True)

    def operator() -> None:
        for _ in range(2 * len(proc.actions)):
            time.sleep(0.15)
            rec.commands.put("next")

    threading.Thread(target=operator, daemon=True).start()
    rec.run()
    prompts = [e["text"] for e in events(tmp_path / "g") if e["kind"] == "prompt"]
    assert prompts[0] == proc.actions[0].prompt and prompts[1] == RECORDING_INITIATED and prompts[-1] == ASSEMBLY_COMPLETE
    assert len(prompts) == 2 * len(proc.actions) + 1
    assert json.loads((tmp_path / "g" / "session.json").read_text())["stop_reason"] == "assembly complete"
    log = events(tmp_path / "g")
    complete = next(e["host_time_ns"] for e in log if e.get("text") == ASSEMBLY_COMPLETE)
    stop = next(e["host_time_ns"] for e in log if e["kind"] == "stop")
    assert 0.6 <= (stop - complete) / 1e9 < 1.5  # recorded on for stop_delay_s, so the analysis sees the finished workpiece
    assert [e["stage"] for e in events(tmp_path / "g") if e["kind"] == "prompt" and "stage" in e] == [2, 3, 4, 5, 6]
    derived = (tmp_path / "g" / "stage_labels.derived.csv").read_text(encoding="utf-8")  # from the confirmations
    assert derived.startswith("# derived from the operator's confirmations") and "start_s,end_s,stage" in derived


def test_build_sources_maps_devices_onto_the_rig() -> None:
    rig = kinect_rig()
    sources, _ = build_sources("kinect,webcam:2,webcam:0", rig)
    assert [type(s).__name__ for s in sources] == ["KinectSource", "WebcamSource", "WebcamSource"]
    assert [s.name for s in sources] == ["kinect", "left", "right"] and sources[1].index == 2
    sources, _ = build_sources("webcam:0=right", rig)
    assert sources[0].name == "right"
    with pytest.raises(SourceError, match="expected sim, replay:PATH"):
        build_sources("gopro", rig)
    with pytest.raises(SourceError, match="not a K4A colour resolution"):
        build_sources("kinect", small_rig())


# --- signals and crashes ------------------------------------------------------------------------


def _start_recording(out: Path, *extra: str) -> subprocess.Popen:
    cmd = [*ASMCHECK, "record", str(out), "--source", "sim", "--no-guidance", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def _rows(ts: Path) -> int:
    """Frames a stream's timestamp table holds so far (its complete lines after the header)."""
    return ts.read_text(encoding="utf-8").count("\n") - 1


def _wait_for_frames(out: Path, proc: subprocess.Popen, rows: int, timeout_s: float = 90.0) -> None:
    ts = out / "streams" / "left.ts.csv"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if ts.exists() and _rows(ts) >= rows:
            return
        if proc.poll() is not None:
            raise AssertionError(f"recorder exited early: {proc.communicate()[1]}")
        time.sleep(0.1)
    raise AssertionError("the recorder did not get going")


@pytest.mark.slow
def test_sigterm_finalises_the_session(tmp_path: Path) -> None:
    out = tmp_path / "term"
    proc = _start_recording(out)
    try:
        _wait_for_frames(out, proc, 45)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    session = open_session(out)
    assert session.complete
    assert json.loads((out / "session.json").read_text())["stop_reason"] == "SIGTERM"
    assert not list((out / "streams").glob("*.part"))


@pytest.mark.slow
def test_sigkill_loses_only_the_last_frames_written(tmp_path: Path) -> None:
    """SIGKILL mid-segment: of the frames each stream's timestamp table held just before the kill (each row is
    written after its frame went to the muxer), all but the last one are in the session, and every one decodes.
    Matroska's muxer writes a packet out only when the next one arrives, so the newest frame is in memory
    (:func:`test_session.test_a_killed_writer_loses_only_its_newest_frame`). Counted in frames, not seconds:
    the simulated Kinect renders at a few frames per second, fewer when other processes take the CPU, so the
    age of its last frame says nothing about the writer."""
    out = tmp_path / "kill"
    proc = _start_recording(out)
    try:
        _wait_for_frames(out, proc, 70)
        time.sleep(0.4)  # mid-segment
        written = {t.name.removesuffix(".ts.csv"): _rows(t) for t in (out / "streams").glob("*.ts.csv")}
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    session = open_session(out)
    assert not session.complete and session.status == "recording"
    assert set(written) == set(session.streams)
    for name in session.streams:
        ts = session.timestamps(name)
        assert written[name] >= 2, (name, written[name])  # a loaded CPU renders the simulated Kinect at a frame or two a second
        assert len(ts) >= written[name] - 1, (name, written[name], len(ts))
        assert len(list(session.frames(name))) == len(ts)


def test_record_refuses_an_existing_session(tmp_path: Path, cli) -> None:
    out = write_session(tmp_path / "exists", n_frames=3)
    before = (out / "session.json").read_bytes()
    r = cli("record", out, "--no-guidance", "--duration", "1")
    assert isinstance(r.exception, SessionError)
    assert str(r.exception) == f"{out}: already exists and is not empty; choose a new session folder (nothing was overwritten)"
    assert (out / "session.json").read_bytes() == before


def test_options_are_checked() -> None:
    with pytest.raises(RecorderError, match="--duration"):
        RecordOptions(duration_s=-1)
    assert dataclasses.replace(quick(), queue_s=1.0).queue_s == 1.0


def test_kinect_timeout_and_unplug(tmp_path: Path) -> None:
    source = KinectSource("kinect", 0, 5, resolution="720P", sdk=make_pyk4a([KinectDevice()]))
    source.open()
    with pytest.raises(SourceTimeout):
        source.read(0.02)  # 5 fps: nothing within 20 ms (pyk4a raises K4ATimeoutException)
    assert len(source.read(0.5)) == 2
    source.close()
    device = KinectDevice(unplug_after=20)
    cv = make_cv2({0: WebcamDevice()})
    sources = [KinectSource("kinect", 0, 30, resolution="720P", sdk=make_pyk4a([device])), WebcamSource("left", 0, 96, 64, cv=cv)]
    Recorder(tmp_path / "k", sources, kinect_rig(), load_procedure(), quick(duration_s=1.5), guide=False).run()
    meta = json.loads((tmp_path / "k" / "session.json").read_text())
    assert meta["status"] == "complete"
    assert sorted(f["stream"] for f in meta["failed_streams"]) == ["kinect", "kinect_depth"]
    assert "K4A_WAIT_RESULT_FAILED" in meta["failed_streams"][0]["reason"]
    assert open_session(tmp_path / "k").frame_count("kinect") == 20


def test_start_key_and_quit_before_start(tmp_path: Path) -> None:
    cv = make_cv2({0: WebcamDevice()})
    rec = Recorder(tmp_path / "q", [WebcamSource("left", 0, 96, 64, cv=cv)], small_rig(), load_procedure(), quick(wait_for_start=True), guide=False)
    rec.commands.put("stop")
    assert rec.run() is None and not (tmp_path / "q").exists()
    cv = make_cv2({0: WebcamDevice()})
    rec = Recorder(
        tmp_path / "s", [WebcamSource("left", 0, 96, 64, cv=cv)], small_rig(), load_procedure(), quick(wait_for_start=True, duration_s=0.5), guide=False
    )
    rec.commands.put("next")
    assert rec.run() == tmp_path / "s" and open_session(tmp_path / "s").complete


def test_record_refuses_options_that_would_be_ignored(tmp_path: Path, cli) -> None:
    src = write_session(tmp_path / "src", n_frames=3)
    r = cli("record", tmp_path / "x", "--source", f"replay:{src}", "--scale", "0.5")
    assert isinstance(r.exception, AsmcheckError) and str(r.exception) == "--scale: only for --source sim"
    r = cli("record", tmp_path / "y", "--stage-models", tmp_path)
    assert isinstance(r.exception, AsmcheckError) and str(r.exception) == f"{tmp_path}: --stage-models needs --live"
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


@pytest.mark.slow
def test_bench_record_replays_what_the_devices_deliver_beside_the_previous_design(tmp_path: Path) -> None:
    from recorder.record_bench import Variant, record_variant, render_clip

    clip = render_clip(tmp_path / "clip", seconds=0.2, scale=0.1)
    old = render_clip(tmp_path / "old", seconds=0.2, scale=0.1, registered_depth=True)
    assert open_session(clip).streams["kinect_depth"].spec.geometry == "depth_camera"
    assert open_session(old).meta["schema_version"] == 1
    new = record_variant(clip, tmp_path / "a", Variant("as delivered"), 1.0)
    before = record_variant(old, tmp_path / "b", Variant("previous", previous_design=True), 1.0)
    sizes = {s["name"]: s["size"] for s in new["streams"]}
    assert sizes["kinect_depth"] == "64x58" and sizes["kinect"] == "192x108"  # the depth camera's own size at scale 0.1
    assert {s["name"]: s["size"] for s in before["streams"]}["kinect_depth"] == "192x108"
    # the pictures were muxed as they came: the recording holds the clip's JPEG bytes
    assert next(open_session(tmp_path / "a").packets("kinect")) == next(open_session(clip).packets("kinect"))
