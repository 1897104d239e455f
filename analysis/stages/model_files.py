"""The files of the assembly-stage models: a model folder's ``manifest.json`` and the weights it names.

Two modes: ``single``, one model over all stages; ``group``, one model per stage k over stages
k-1, k, k+1 (two at the ends; :func:`cells`). A folder written by :mod:`analysis.stages.training`
holds ``manifest.json`` and one state dict per cell. :func:`read_manifest` checks the manifest
before any weight is read: its schema (:class:`Manifest`), its cells against the mode, each cell's
classes against its stages, and each weights file's name (inside the folder: no absolute path, no
``..``, no symbolic link leading out) and presence. The networks are built from ultralytics'
packaged configurations (:data:`TASKS`), never from a file, and a weights file's tensors must fit
them by name and shape (:mod:`analysis.model_checks`) before they are loaded. Each problem is one
:class:`recorder.errors.ModelError` naming the file.
"""

from __future__ import annotations

import logging
from functools import cache
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from analysis.model_checks import SUFFIXES, check_fits, read_state_dict, schema_problem, shapes
from recorder.errors import ModelError
from recorder.file_reading import read_json_object

if TYPE_CHECKING:
    import torch

MANIFEST = "manifest.json"
MODES = ("single", "group")
TASKS = {"classify": "yolov8n-cls.yaml", "detect": "yolov8s.yaml"}  # ultralytics' packaged model configurations


def cells(n_stages: int, mode: str) -> dict[int, list[int]]:
    """Model id -> the stages it classifies: one model (id 0) over all, or per stage k its k-1, k, k+1."""
    if mode == "single":
        return {0: list(range(1, n_stages + 1))}
    return {k: [s for s in (k - 1, k, k + 1) if 1 <= s <= n_stages] for k in range(1, n_stages + 1)}


class Cell(BaseModel):
    """One cell of a manifest: the stages its model tells apart, its output classes (the same stages,
    in the network's output order) and its weights file (named inside the folder). Other keys (training
    metrics) are kept as written."""

    model_config = ConfigDict(extra="allow", frozen=True)

    stages: list[int]
    classes: list[int]
    file: str


class Roi(BaseModel):
    """The crop box of the classifiers around the fixture, metres (:func:`analysis.stages.datasets.fixture_roi`)."""

    model_config = ConfigDict(frozen=True)

    margin_m: float
    height_m: float


class Manifest(BaseModel):
    """``manifest.json`` of a stage model folder: what :class:`analysis.stages.models.StageModels` needs.
    Other keys (augmentation, sessions, seed) are kept as written."""

    model_config = ConfigDict(extra="allow", frozen=True)

    task: Literal[tuple(TASKS)]
    mode: Literal[MODES]
    imgsz: int = Field(ge=32)
    stages: int = Field(ge=1)
    roi: Roi
    base: str | None = None  # the packaged configuration it was trained from (always TASKS[task])
    cells: dict[int, Cell]


def read_manifest(folder: Path) -> Manifest:
    """The checked manifest of a stage model folder (nothing of the weights is read; their files exist)."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not folder.is_dir():
        raise ModelError(folder, "not a folder: expected a folder written by `asmcheck train stages`")
    raw = read_json_object(path, ModelError, "missing: not a folder written by `asmcheck train stages`")
    if "roi" not in raw:
        raise ModelError(path, "has no crop box ('roi'): written by an older asmcheck; train the models again")
    try:
        manifest = Manifest.model_validate(raw)
    except ValidationError as exc:
        raise ModelError(path, schema_problem(exc)) from None
    if manifest.base is not None and manifest.base != TASKS[manifest.task]:
        raise ModelError(path, f"base {manifest.base!r}: a {manifest.task} model is built from {TASKS[manifest.task]}")
    plan = cells(manifest.stages, manifest.mode)
    got = {k: c.stages for k, c in manifest.cells.items()}
    if got != plan:
        raise ModelError(path, f"cells {got}: a {manifest.mode} model of {manifest.stages} stages has the cells {plan}")
    for k, cell in manifest.cells.items():
        if sorted(cell.classes) != sorted(cell.stages):
            raise ModelError(path, f"cells.{k}.classes {cell.classes}: expected the cell's stages {cell.stages}, each once")
        weights_file(folder, cell.file, f"cells.{k}.file")
    return manifest


def weights_file(folder: Path, name: str, key: str) -> Path:
    """The weights file ``name`` of a manifest (``key`` names the entry in messages), if it lies inside
    ``folder``: a relative name without ``..`` that no symbolic link leads out of, and a file there."""
    manifest = folder / MANIFEST
    if PurePosixPath(name).is_absolute() or PureWindowsPath(name).is_absolute() or PureWindowsPath(name).drive:
        raise ModelError(manifest, f"{key} {name!r}: an absolute path; a weights file is named inside the model folder")
    if ".." in PurePosixPath(name.replace("\\", "/")).parts:
        raise ModelError(manifest, f"{key} {name!r}: leaves the model folder ('..'); a weights file is named inside it")
    path = folder / name
    if not path.resolve().is_relative_to(folder.resolve()):
        raise ModelError(manifest, f"{key} {name!r}: a symbolic link out of the model folder; a weights file lies inside it")
    if path.suffix not in SUFFIXES:
        raise ModelError(manifest, f"{key} {name!r}: expected a weights file ending in {' or '.join(SUFFIXES)}")
    if not path.is_file():
        raise ModelError(path, f"missing: the weights file {key} of {MANIFEST} names")
    return path


def stage_network(task: str, n_classes: int) -> torch.nn.Module:
    """An untrained network of ``task`` with ``n_classes`` outputs, from ultralytics' packaged configuration."""
    from ultralytics.nn.tasks import ClassificationModel, DetectionModel

    logging.getLogger("ultralytics").setLevel(logging.WARNING)  # it announces every model it builds (set after its import configures it)
    build = ClassificationModel if task == "classify" else DetectionModel
    return build(TASKS[task], nc=n_classes, verbose=False)


@cache
def class_tensors(task: str) -> frozenset[str]:
    """The tensors of ``task``'s network whose first dimension is the number of classes (its class layer)."""
    one, two = (shapes(stage_network(task, n)) for n in (1, 2))
    return frozenset(k for k in one if one[k] != two[k])


def load_cell(folder: Path, manifest: Manifest, cell: int) -> torch.nn.Module:
    """The network of one cell of a checked folder (:func:`read_manifest`), its weights loaded, in eval mode."""
    info = manifest.cells[cell]
    path = Path(folder) / info.file
    net = stage_network(manifest.task, len(info.classes))
    state = read_state_dict(path)
    check_fits(path, state, shapes(net), f"{TASKS[manifest.task]} with {len(info.classes)} classes (cell {cell} of {MANIFEST})")
    net.load_state_dict(state)
    return net.eval()


def starting_weights(path: Path, task: str) -> dict[str, torch.Tensor]:
    """The state dict that ``--weights`` names, checked against ``task``'s packaged network: every tensor
    by name and shape, of the class layer (:func:`class_tensors`) with any number of classes."""
    state = read_state_dict(path)
    check_fits(path, state, shapes(stage_network(task, 1)), f"{TASKS[task]} (the network of --task {task})", class_tensors(task))
    return state
