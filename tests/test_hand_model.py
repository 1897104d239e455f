from __future__ import annotations

import zipfile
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


def test_provision_keeps_a_valid_cache(tmp_path: Path) -> None:
    dest = _bundle(tmp_path / "hand_landmarker.task")
    before = dest.read_bytes()
    model = hand_model.provision(dest, try_official=False)
    assert model.path == dest and dest.read_bytes() == before
