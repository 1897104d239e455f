"""Model files are data, never code: a pickle payload given as weights does not run, and every broken
model folder (stage models' manifest.json and weights, a similarity model's model.json and
model.safetensors) is one line naming the file, exit code 2, before a weight is loaded."""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, TINY_TRAINING, run_main
from motion_fakes import motion, write_fpha

from analysis.model_checks import read_state_dict
from analysis.similarity.model import load_model
from analysis.stages.model_files import read_manifest, stage_network, starting_weights
from analysis.stages.models import StageModels
from recorder.errors import ModelError

SHIPPED = REPO / "asmcheck" / "models"


def asmcheck(*args: str | Path) -> subprocess.CompletedProcess:
    """The real command line, in a new process (how a user runs it), for the pickle payload; the other broken
    files go through the console script's entry point in this process (:func:`conftest.run_main`)."""
    env = {**os.environ, "COLUMNS": "200", "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "asmcheck", *map(str, args)], capture_output=True, text=True, cwd=REPO, env=env, timeout=300)


def one_line_error(result: subprocess.CompletedProcess, *needles: str) -> None:
    """Exit code 2 and one line on stderr, no traceback, with every needle in it."""
    assert result.returncode == 2, (result.stdout, result.stderr)
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


class Payload:
    """Pickles as a call that writes ``marker``: unpickling it runs code from the file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"import pathlib; pathlib.Path({str(self.marker)!r}).write_text('the payload ran')",))


def write_payload(path: Path, marker: Path) -> Path:
    """A ``.pt`` file as ``torch.save`` writes it, whose unpickling would create ``marker``."""
    import torch

    torch.save({"model": Payload(marker), "epoch": 0}, path)
    return path


@pytest.mark.slow
def test_a_pickle_payload_given_as_weights_does_not_run(tiny_sessions: list[Path], tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    evil = write_payload(tmp_path / "evil.pt", marker)
    r = asmcheck("train", "stages", "--sessions", *tiny_sessions, "--out", tmp_path / "out", "--mode", "single", "--weights", evil, "--epochs", "1")
    one_line_error(r, str(evil), "Unsupported global", "unpickling them could run code from the file", "safetensors")
    assert not marker.exists()
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_starting_weights_are_state_dicts_of_the_tasks_network(tmp_path: Path) -> None:
    import torch
    from safetensors.torch import save_file

    state = stage_network("classify", 3).state_dict()
    torch.save(state, tmp_path / "plain.pt")
    torch.save({"state_dict": state, "epoch": 4}, tmp_path / "held.pt")
    save_file(state, tmp_path / "w.safetensors")
    for name in ("plain.pt", "held.pt", "w.safetensors"):  # any number of classes: the class layer is the model's own
        assert set(starting_weights(tmp_path / name, "classify")) == set(state)
    with pytest.raises(ModelError, match=r"w\.safetensors: does not fit yolov8s\.yaml \(the network of --task detect\): \d+ tensors missing"):
        starting_weights(tmp_path / "w.safetensors", "detect")
    torch.save([state["model.0.conv.weight"]], tmp_path / "list.pt")
    with pytest.raises(ModelError, match=r"list\.pt: not a state dict"):
        read_state_dict(tmp_path / "list.pt")
    (tmp_path / "w.ckpt").write_bytes(b"")
    with pytest.raises(ModelError, match=r"w\.ckpt: expected a weights file ending in \.safetensors or \.pt"):
        read_state_dict(tmp_path / "w.ckpt")
    with pytest.raises(ModelError, match="a pickle or a truncated file"):
        read_state_dict(write_payload(tmp_path / "evil.safetensors", tmp_path / "marker"))
    with pytest.raises(ModelError, match=r"evil\.pt: holds Python objects beyond tensors \(Unsupported global: GLOBAL .*exec\)"):
        read_state_dict(write_payload(tmp_path / "evil.pt", tmp_path / "marker"))
    assert not (tmp_path / "marker").exists()


@pytest.mark.slow
def test_training_starts_from_a_safetensors_file(tiny_sessions: list[Path], tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from safetensors.torch import save_file

    from analysis.stages.training import train_stage_models
    from recorder.config import load_procedure

    save_file(stage_network("classify", 3).state_dict(), tmp_path / "start.safetensors")  # 3 classes: the six-stage model keeps its own class layer
    with caplog.at_level(logging.INFO, logger="analysis.stages.ultralytics_env"):
        manifest = train_stage_models(
            tiny_sessions, tmp_path / "m", load_procedure(), mode="single", epochs=1, weights=tmp_path / "start.safetensors", **TINY_TRAINING
        )
    assert "started from the given weights: 156 of 158 tensors" in caplog.text
    assert manifest["cells"]["0"]["classes"] == [1, 2, 3, 4, 5, 6]
    assert StageModels(tmp_path / "m").models[0][1] == [1, 2, 3, 4, 5, 6]


# --- broken model folders ------------------------------------------------------------------------


def stage_folder(tmp_path: Path) -> Path:
    """A copy of the shipped single stage model (six stages, float16 weights)."""
    return Path(shutil.copytree(SHIPPED / "stages", tmp_path / "stages"))


def edit_manifest(folder: Path, edit) -> Path:
    path = folder / "manifest.json"
    manifest = json.loads(path.read_text())
    edit(manifest)
    path.write_text(json.dumps(manifest))
    return folder


def eval_stages(folder: Path) -> subprocess.CompletedProcess:
    return run_main("eval", "stages", "--models", folder, "--sessions", folder / "never-read")  # the models are loaded first


def test_the_shipped_models_load() -> None:
    assert read_manifest(SHIPPED / "stages").cells[0].file == "model_0.pt"
    assert set(StageModels(SHIPPED / "stages").models) == {0}
    assert load_model(SHIPPED / "similarity").config.d_model == 64


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda m: m.pop("task"), "manifest.json: task: Field required"),
        (lambda m: m["cells"]["0"].update(classes=[1, 2, 3, 4, 5, 7]), "manifest.json: cells.0.classes [1, 2, 3, 4, 5, 7]: expected the cell's stages"),
        (lambda m: m["cells"]["0"].update(file="../../etc/passwd"), "manifest.json: cells.0.file '../../etc/passwd': leaves the model folder"),
        (lambda m: m["cells"]["0"].update(file="/etc/passwd"), "manifest.json: cells.0.file '/etc/passwd': an absolute path"),
    ],
    ids=["missing-key", "wrong-classes", "dotdot", "absolute"],
)
def test_a_broken_stage_manifest_is_one_line(tmp_path: Path, edit, needle: str) -> None:
    folder = edit_manifest(stage_folder(tmp_path), edit)
    one_line_error(eval_stages(folder), str(folder), needle)


def test_a_missing_stage_weights_file_is_one_line(tmp_path: Path) -> None:
    folder = stage_folder(tmp_path)
    (folder / "model_0.pt").unlink()
    one_line_error(eval_stages(folder), f"{folder / 'model_0.pt'}: missing")


def test_stage_manifests_are_checked_before_any_weight(tmp_path: Path) -> None:
    import torch

    folder = stage_folder(tmp_path)
    outside = tmp_path / "outside.pt"
    shutil.copy(folder / "model_0.pt", outside)
    (folder / "link.pt").symlink_to(outside)
    edit_manifest(folder, lambda m: m["cells"]["0"].update(file="link.pt"))
    with pytest.raises(ModelError, match=re.escape("cells.0.file 'link.pt': a symbolic link out of the model folder")):
        StageModels(folder)
    edit_manifest(folder, lambda m: m.update(mode="group"))
    with pytest.raises(ModelError, match=r"cells \{0: \[1, 2, 3, 4, 5, 6\]\}: a group model of 6 stages has the cells \{1: \[1, 2\], 2: \[1, 2, 3\]"):
        StageModels(folder)
    edit_manifest(folder, lambda m: m.update(mode="single", base="yolov8x-cls.yaml"))
    with pytest.raises(ModelError, match=re.escape("base 'yolov8x-cls.yaml': a classify model is built from yolov8n-cls.yaml")):
        StageModels(folder)
    edit_manifest(folder, lambda m: (m.pop("base"), m["cells"]["0"].update(file="model_0.pt")))
    torch.save(stage_network("classify", 3).state_dict(), folder / "model_0.pt")
    fits = re.escape("model_0.pt: does not fit yolov8n-cls.yaml with 6 classes (cell 0 of manifest.json): 2 tensors of another shape")
    with pytest.raises(ModelError, match=fits):
        StageModels(folder)
    marker = tmp_path / "marker"
    write_payload(folder / "model_0.pt", marker)
    with pytest.raises(ModelError, match=r"model_0\.pt: holds Python objects beyond tensors"):
        StageModels(folder)
    assert not marker.exists()


def similarity_folder(tmp_path: Path) -> Path:
    """A copy of the shipped similarity model (d_model 64, an action-class head)."""
    return Path(shutil.copytree(SHIPPED / "similarity", tmp_path / "similarity"))


@pytest.fixture
def fpha(tmp_path: Path) -> str:
    """``--data`` of a few synthetic FPHA motions."""
    rng = np.random.default_rng(0)
    write_fpha(tmp_path / "fpha", [motion(k % 2, 20, rng, subject="Subject_1") for k in range(4)])
    return f"fpha:{tmp_path / 'fpha'}"


@pytest.mark.slow
def test_a_pickle_in_place_of_the_similarity_weights_is_one_line(tmp_path: Path, fpha: str) -> None:
    folder = similarity_folder(tmp_path)
    marker = tmp_path / "marker"
    write_payload(folder / "model.safetensors", marker)
    one_line_error(run_main("eval", "similarity", "--model", folder, "--data", fpha), f"{folder / 'model.safetensors'}: not a safetensors file")
    assert not marker.exists()


@pytest.mark.slow
def test_truncated_similarity_weights_are_one_line(tmp_path: Path, fpha: str) -> None:
    folder = similarity_folder(tmp_path)
    weights = folder / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    one_line_error(run_main("eval", "similarity", "--model", folder, "--data", fpha), f"{weights}: not a safetensors file", "a truncated file")


@pytest.mark.slow
def test_a_wrong_d_model_is_one_line(tmp_path: Path, fpha: str) -> None:
    folder = similarity_folder(tmp_path)
    meta = json.loads((folder / "model.json").read_text())
    meta["config"]["d_model"] = 32
    (folder / "model.json").write_text(json.dumps(meta))
    one_line_error(
        run_main("eval", "similarity", "--model", folder, "--data", fpha),
        f"{folder / 'model.safetensors'}: does not fit the network of model.json (d_model 32, ff 128, 2 layers)",
        "tensors of another shape",
    )


def test_a_broken_model_json_is_one_line(tmp_path: Path) -> None:
    folder = similarity_folder(tmp_path)
    path = folder / "model.json"
    good = json.loads(path.read_text())
    for edit, message in [
        (lambda m: m.pop("threshold"), "threshold: Field required"),
        (lambda m: m["config"].update(heads=3), "d_model 64 with heads 3: expected an even d_model, a multiple of heads"),
        (lambda m: m["config"].update(depth=2), "config: unknown keys depth"),
        (lambda m: m["config"]["normalisation"].update(frame="palm"), "config.normalisation.frame: Input should be 'wrist_trajectory' or 'wrist'"),
    ]:
        meta = json.loads(json.dumps(good))
        edit(meta)
        path.write_text(json.dumps(meta))
        with pytest.raises(ModelError, match=f"^{re.escape(str(path))}: .*{re.escape(message)}"):
            load_model(folder)
    path.write_text("{")
    with pytest.raises(ModelError, match=re.escape("model.json: not valid JSON")):
        load_model(folder)
