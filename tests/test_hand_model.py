from __future__ import annotations

import hashlib
import io
import subprocess
import zipfile
from dataclasses import replace
from pathlib import Path

import pytest

from analysis.hands import hand_model
from recorder.errors import AsmcheckError


def _bundle(path: Path, members=("hand_detector.tflite", "hand_landmarks_detector.tflite")) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for m in members:
            zf.writestr(m, b"tflite")
    return path


def test_resolution_order(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv(hand_model.ENV_VAR, raising=False)
    with pytest.raises(AsmcheckError, match="hand landmarker model not found \\(user cache\\)"):
        hand_model.resolve()
    cached = hand_model.cache_path()
    cached.parent.mkdir(parents=True)
    _bundle(cached)
    assert hand_model.resolve().source == "user cache"
    env = _bundle(tmp_path / "env.task")
    monkeypatch.setenv(hand_model.ENV_VAR, str(env))
    assert hand_model.resolve().path == env
    explicit = _bundle(tmp_path / "explicit.task")
    assert hand_model.resolve(explicit).source == "--hand-model"


def test_invalid_bundles_are_named(tmp_path: Path) -> None:
    not_zip = tmp_path / "a.task"
    not_zip.write_bytes(b"nope")
    with pytest.raises(AsmcheckError, match=r"a\.task: not a MediaPipe model bundle"):
        hand_model.resolve(not_zip)
    partial = _bundle(tmp_path / "b.task", members=("hand_detector.tflite",))
    with pytest.raises(AsmcheckError, match=r"hand_landmarks_detector\.tflite is missing"):
        hand_model.resolve(partial)


def _pin_fake_members(monkeypatch) -> None:
    """Pin the wheel's members to the bytes ``_bundle`` writes."""
    fake = hashlib.sha256(b"tflite").hexdigest()
    monkeypatch.setattr(hand_model, "WHEEL_MEMBERS", {n: replace(m, sha256=fake) for n, m in hand_model.WHEEL_MEMBERS.items()})


def _offline(monkeypatch, official: bytes | None = None, wheel_member: bytes = b"tflite") -> None:
    """No network: the official download answers ``official`` (None: fails), pip "downloads" a wheel holding ``wheel_member``."""

    def urlopen(url: str, timeout: float):
        if official is None:
            raise OSError("offline")
        return io.BytesIO(official)

    def run(cmd: list[str], **kwargs) -> subprocess.CompletedProcess:
        folder = Path(cmd[cmd.index("-d") + 1])
        with zipfile.ZipFile(folder / "mediapipe-0.10.21-py3-none-any.whl", "w") as wheel:
            for m in hand_model.WHEEL_MEMBERS.values():
                wheel.writestr(m.path, wheel_member)
        return subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.setattr(hand_model.urllib.request, "urlopen", urlopen)
    monkeypatch.setattr(hand_model.subprocess, "run", run)


def test_provision_keeps_a_pinned_cache(tmp_path: Path, monkeypatch) -> None:
    _pin_fake_members(monkeypatch)
    _offline(monkeypatch, wheel_member=b"other")
    dest = _bundle(tmp_path / "hand_landmarker.task")
    before = dest.read_bytes()
    model = hand_model.provision(dest, try_official=False)
    assert model.path == dest and dest.read_bytes() == before


def test_provision_builds_a_byte_stable_bundle_from_pinned_members(tmp_path: Path, monkeypatch) -> None:
    _pin_fake_members(monkeypatch)
    _offline(monkeypatch)
    first = hand_model.provision(tmp_path / "a.task")
    assert first.source == "built from the mediapipe==0.10.21 wheel" and hand_model.is_pinned(first.path)
    assert hand_model.provision(tmp_path / "b.task").path.read_bytes() == first.path.read_bytes()


def test_provision_refuses_what_differs_from_its_pin(tmp_path: Path, monkeypatch) -> None:
    _offline(monkeypatch, official=b"not the official bundle")
    with pytest.raises(AsmcheckError, match=r"hand_landmarker\.task: sha256 [0-9a-f]{64} differs from the pinned fbc2a300"):
        hand_model.provision(tmp_path / "a.task")
    _offline(monkeypatch, wheel_member=b"tampered")
    with pytest.raises(AsmcheckError, match=r"palm_detection_full\.tflite: sha256 [0-9a-f]{64} differs from the pinned 1b14e942.*: refused"):
        hand_model.provision(tmp_path / "a.task", try_official=False)
    assert not (tmp_path / "a.task").exists() and not (tmp_path / "a.part").exists()


def test_the_provisioned_cache_is_pinned() -> None:
    """The bundle the tests analyse with (the user cache) is one of the pinned ones."""
    path = hand_model.cache_path()
    if not path.is_file():
        pytest.skip("no provisioned hand model")
    assert hand_model.is_pinned(path)
