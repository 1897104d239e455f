"""Assembly-stage classifiers (thesis 3.2): datasets from sessions, training, loading, prediction.

The classifier looks at the fixture, not the whole frame: each view's region of interest is the
fixture box of the procedure (plus a margin) projected into that camera, so the workpiece fills the
image the model sees. Datasets are ultralytics classification folders; train/val are split by
session, never by frame (neighbouring frames are near-duplicates). Two modes (thesis 3.2.3):
``single``, one model over all stages; ``group``, one model per stage k over stages k-1, k, k+1
(two at the ends). Models are built from ultralytics' packaged ``yolov8n-cls.yaml`` (nothing is
downloaded), trained offline on the CPU, and saved as plain state dicts loaded with
``torch.load(weights_only=True)``; a group is one folder with ``manifest.json``.
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from recorder.config import Procedure
from recorder.errors import AsmcheckError
from recorder.rig import Camera, project
from recorder.session import open_session

if TYPE_CHECKING:
    import torch

logger = logging.getLogger(__name__)

MANIFEST = "manifest.json"
MODES = ("single", "group")
# Augmentation for fixture crops. ultralytics' ImageNet defaults hurt here: its random resized crop
# (half the area) and random erasing cut away the very part that tells two stages apart (a screw
# is a few pixels), and RandAugment's colour operations blur the part colours. Kept: flips, mild
# colour and brightness jitter (lighting varies between stations).
TTA = ("flip", "none")  # test-time augmentation of :meth:`StageModels.scores`
AUGMENT = {"scale": 0.0, "erasing": 0.0, "auto_augment": None, "hsv_h": 0.01, "hsv_s": 0.3, "hsv_v": 0.3, "fliplr": 0.5}


ROI_MARGIN_M = 0.015  # fixture box grown by this much on every side
ROI_HEIGHT_M = 0.10  # and upwards by this much (the assembled workpiece's height)


def fixture_roi(camera: Camera, procedure: Procedure, margin_m: float = ROI_MARGIN_M, height_m: float = ROI_HEIGHT_M) -> tuple[int, int, int, int]:
    """Square pixel box ``(x0, y0, x1, y1)`` around the procedure's fixture (grown by ``margin_m``, and
    upwards by ``height_m``, the workpiece's height) as seen by ``camera``, clipped to the image."""
    if procedure.fixture is None:
        raise AsmcheckError(None, "the procedure has no [fixture]: the stage models need its position")
    c = np.array(procedure.fixture.center_m)
    h = np.array(procedure.fixture.size_m) / 2 + margin_m
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h + c
    corners = np.vstack([corners, corners - [0.0, 0.0, height_m]])  # the workpiece grows upwards (world -z)
    px = project(camera, corners)
    px = px[np.all(np.isfinite(px), axis=1)]
    if not len(px):
        raise AsmcheckError(None, f"the fixture is not in front of camera {camera.name!r}")
    x0, y0 = px.min(axis=0)
    x1, y1 = px.max(axis=0)
    side = max(x1 - x0, y1 - y0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    x0, x1 = int(max(0, cx - side / 2)), int(min(camera.width, cx + side / 2))
    y0, y1 = int(max(0, cy - side / 2)), int(min(camera.height, cy + side / 2))
    return x0, y0, x1, y1


def crop(image: np.ndarray, roi: tuple[int, int, int, int], size: int) -> np.ndarray:
    """The ROI of a BGR image, resized to ``size x size``."""
    x0, y0, x1, y1 = roi
    return cv2.resize(image[y0:y1, x0:x1], (size, size), interpolation=cv2.INTER_AREA)


def cells(n_stages: int, mode: str) -> dict[int, list[int]]:
    """Model id -> the stages it classifies: one model (id 0) over all, or per stage k its k-1, k, k+1."""
    if mode == "single":
        return {0: list(range(1, n_stages + 1))}
    return {k: [s for s in (k - 1, k, k + 1) if 1 <= s <= n_stages] for k in range(1, n_stages + 1)}


@dataclass
class Sample:
    """One training image: which session, view and frame, and its stage."""

    session: str
    view: str
    frame: int
    stage: int
    box: tuple[float, float, float, float] | None = None  # workpiece x0, y0, x1, y1 px, where known (the simulator's truth)


LABELS_FILE = "stage_labels.csv"  # SESSION/stage_labels.csv: start_s,end_s,stage (seconds from the session's first frame)


def read_stage_labels(path: Path, n_stages: int) -> np.ndarray:
    """An engineer's labelled time ranges: ``(R, 3)`` float rows ``start_s, end_s, stage``.

    The CSV has the header ``start_s,end_s,stage``; times are seconds from the session's first frame
    (the earliest host timestamp of any stream), ranges half-open ``[start, end)`` and not overlapping.
    """
    try:
        lines = [ln.strip() for ln in Path(path).read_text(encoding="utf-8").splitlines() if ln.strip() and not ln.startswith("#")]
    except (OSError, UnicodeDecodeError) as e:
        raise AsmcheckError(path, f"cannot be read: {e}") from None
    if not lines or [c.strip() for c in lines[0].split(",")] != ["start_s", "end_s", "stage"]:
        raise AsmcheckError(path, "expected the header 'start_s,end_s,stage'")
    rows = []
    for i, line in enumerate(lines[1:], start=2):
        try:
            a, b, k = (c.strip() for c in line.split(","))
            row = (float(a), float(b), int(k))
        except ValueError:
            raise AsmcheckError(path, f"row {i}: expected 'start_s,end_s,stage' (numbers), got {line!r}") from None
        if not row[0] < row[1]:
            raise AsmcheckError(path, f"row {i}: start_s must be before end_s")
        if not 1 <= row[2] <= n_stages:
            raise AsmcheckError(path, f"row {i}: stage {row[2]} is not one of the procedure's stages 1..{n_stages}")
        rows.append(row)
    out = np.array(sorted(rows), float).reshape(-1, 3)
    if np.any(out[1:, 0] < out[:-1, 1]):
        raise AsmcheckError(path, "time ranges overlap")
    return out


SAMPLING = ("even", "dense")  # every stride-th frame of every stage (the default), or short stages' frames more densely


def stage_strides(stages: np.ndarray, stride: int) -> dict[int, int]:
    """Per-stage frame step of one view's labels ``(N,)`` (0: unlabelled): ``stride`` for a stage of
    the median length, proportionally less (at least 1) for a shorter one.

    A stage that lasts a third of the median (the last one, in simulated sessions) is then sampled at
    every frame instead of every ``stride``-th, so it gives about as many distinct images as the
    others, where oversampling alone would repeat a third as many.
    """
    ids, counts = np.unique(stages[stages > 0], return_counts=True)
    if not len(ids):
        return {}
    ref = float(np.median(counts))
    return {int(s): int(np.clip(round(stride * n / ref), 1, stride)) for s, n in zip(ids, counts, strict=True)}


def session_samples(session_path: Path, stride: int, n_stages: int, sampling: str = "even") -> list[Sample]:
    """Labelled frames of a session: every ``stride``-th frame of every colour stream, and with
    ``sampling="dense"`` shorter stages more densely (:func:`stage_strides`).

    Labels come from ``SESSION/stage_labels.csv`` where an engineer wrote one (frames outside every
    range are left out), else from the simulator's truth (``ground_truth/<view>.stage.npy``).
    """
    if sampling not in SAMPLING:
        raise ValueError(f"sampling must be one of {SAMPLING}, got {sampling!r}")
    session_path = Path(session_path)
    session = open_session(session_path)
    csv = session_path / LABELS_FILE
    ranges = read_stage_labels(csv, n_stages) if csv.is_file() else None
    t0 = min(int(session.timestamps(n).host_time_ns[0]) for n in session.streams if session.frame_count(n))
    out = []
    for name, info in session.streams.items():
        if info.spec.kind != "colour":
            continue
        n = session.frame_count(name)
        if ranges is not None:
            t_s = (session.timestamps(name).host_time_ns - t0) / 1e9
            row = np.searchsorted(ranges[:, 0], t_s, side="right") - 1
            inside = (row >= 0) & (t_s < ranges[np.clip(row, 0, None), 1])
            stages = np.where(inside, ranges[np.clip(row, 0, None), 2], 0).astype(int)
        else:
            path = session_path / "ground_truth" / f"{name}.stage.npy"
            if not path.is_file():
                raise AsmcheckError(session_path, f"has no stage labels: write {LABELS_FILE} (start_s,end_s,stage) or use a simulated session")
            stages = np.load(path)
        box_path = session_path / "ground_truth" / f"{name}.bbox.npy"
        boxes = np.load(box_path) if box_path.is_file() else None
        stages = np.asarray(stages[:n])
        if sampling == "dense":
            steps = stage_strides(stages, stride)
            frames = np.sort(np.concatenate([np.flatnonzero(stages == s)[::step] for s, step in steps.items()] or [np.zeros(0, int)]))
        else:
            frames = np.flatnonzero(stages[::stride] > 0) * stride
        for i in frames:
            box = None if boxes is None or not np.all(np.isfinite(boxes[i])) else tuple(float(v) for v in boxes[i])
            out.append(Sample(str(session_path), name, int(i), int(stages[i]), box))
    return out


def letterbox(image: np.ndarray, size: int) -> np.ndarray:
    """A BGR frame scaled so its long side is ``size`` and padded (grey 114, centred) to ``size x size``,
    as ultralytics feeds detection models."""
    h, w = image.shape[:2]
    f = size / max(h, w)
    nw, nh = max(1, round(w * f)), max(1, round(h * f))
    out = np.full((size, size, 3), 114, np.uint8)
    x0, y0 = (size - nw) // 2, (size - nh) // 2
    out[y0 : y0 + nh, x0 : x0 + nw] = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return out


def write_images(
    samples: Sequence[Sample], folder: Path, size: int, procedure: Procedure, margin_m: float, height_m: float, task: str = "classify"
) -> list[tuple[Path, int, tuple[float, float, float, float] | None]]:
    """Write every sample's model input: the fixture crop into ``folder/stage<k>/`` (classify), or the
    whole frame, long side ``size``, into ``folder/`` (detect). Returns ``(file, stage, box)`` with the
    box normalised ``cx, cy, w, h`` (detect, where known)."""
    by_stream: dict[tuple[str, str], list[Sample]] = {}
    for s in samples:
        by_stream.setdefault((s.session, s.view), []).append(s)
    written = []
    for (session_path, view), items in by_stream.items():
        session = open_session(session_path)
        spec = session.streams[view].spec
        roi = fixture_roi(session.rig()[spec.camera], procedure, margin_m, height_m)
        wanted = {s.frame: s for s in items}
        for i, frame in enumerate(session.frames(view, 0, max(wanted) + 1)):
            s = wanted.get(i)
            if s is None:
                continue
            name = f"{Path(session_path).name}_{view}_{i:06d}.png"
            if task == "classify":
                path = folder / f"stage{s.stage}" / name
                path.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(path), crop(frame, roi, size))
                written.append((path, s.stage, None))
                continue
            f = size / max(spec.width, spec.height)
            path = folder / name
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), cv2.resize(frame, (max(1, round(spec.width * f)), max(1, round(spec.height * f))), interpolation=cv2.INTER_AREA))
            box = None
            if s.box is not None:
                x0, y0, x1, y1 = s.box
                box = ((x0 + x1) / 2 / spec.width, (y0 + y1) / 2 / spec.height, (x1 - x0) / spec.width, (y1 - y0) / spec.height)
            written.append((path, s.stage, box))
    return written


CELL_IMAGES = ("neighbours", "all")
DEFAULT_EPOCHS = {"single": 10, "group": 8}  # group: its cells see 1.4 times the images per epoch (cell_images "all"); README
FAR_SHARE = 0.5  # cell_images "all": the other stages' images on one side, at most this share of the near stage's count


def _check_cell_images(cell_images: str) -> None:
    if cell_images not in CELL_IMAGES:
        raise AsmcheckError(None, f"--cell-images {cell_images!r}: expected one of {', '.join(CELL_IMAGES)}")


def cell_items(items: Sequence[tuple[Path, int, object]], stages: list[int], cell_images: str = "neighbours") -> list[tuple[Path, int, object]]:
    """The ``(file, label stage, box)`` items one model learns from, out of every written image.

    ``neighbours`` (the thesis): only the images of ``stages``. ``all`` also labels images of the
    stages beyond a cell's ends with the end they lie beyond (a cell over 2, 3, 4 learns stage 1 as
    "2: before 3" and 5, 6 as "4: after 3"), evenly subsampled to at most ``FAR_SHARE`` of that end's
    own count: the question a cell answers at its edges (is part k placed yet?) is then also learnt
    from the images of every other stage, not only from the third of the images it covers.
    """
    _check_cell_images(cell_images)
    out = [it for it in items if it[1] in stages]
    if cell_images == "neighbours":
        return out
    lo, hi = min(stages), max(stages)
    for end, far in ((lo, [it for it in items if it[1] < lo]), (hi, [it for it in items if it[1] > hi])):
        n = int(FAR_SHARE * sum(1 for it in items if it[1] == end))
        if far and n:
            pick = np.unique(np.linspace(0, len(far) - 1, min(n, len(far))).round().astype(int))
            out += [(far[i][0], end, far[i][2]) for i in pick]
    return out


def _detection_cell(data: Path, cell_stages: list[int], written: dict[str, list]) -> Path:
    """An ultralytics detection dataset for one cell (hard links + YOLO labels, class = index in the cell);
    ``written`` holds each split's ``(file, label stage, box)`` items of the cell."""
    for split, items in written.items():
        for path, stage, box in items:
            img = data / "images" / split / path.name
            img.parent.mkdir(parents=True, exist_ok=True)
            os.link(path, img)
            label = data / "labels" / split / f"{path.stem}.txt"
            label.parent.mkdir(parents=True, exist_ok=True)
            label.write_text("" if box is None else f"{cell_stages.index(stage)} {box[0]:.6f} {box[1]:.6f} {box[2]:.6f} {box[3]:.6f}\n", encoding="utf-8")
    yaml = data / "data.yaml"
    names = "\n".join(f"  {i}: stage{st}" for i, st in enumerate(cell_stages))
    yaml.write_text(f"path: {data}\ntrain: images/train\nval: images/val\nnames:\n{names}\n", encoding="utf-8")
    return yaml


def _balance(split: Path, target: int) -> None:
    """Oversample every class folder of ``split`` to ``target`` images (hard links, cycling through the
    originals): the last stage is short in every session and would otherwise be learnt as its neighbour."""
    for folder in split.iterdir():
        files = sorted(folder.iterdir())
        for i in range(target - len(files)):
            f = files[i % len(files)]
            os.link(f, folder / f"{f.stem}_dup{i}{f.suffix}")


HEAD = "model.9.linear."  # yolov8n-cls's class layer: weight (classes, 1280), bias (classes,)


def _start_from(state: dict, classes: list[int]) -> Callable:
    """An ultralytics callback that copies ``state`` (a state dict, e.g. the single model's, whose class
    layer's rows are ``classes``) into the model being trained: every tensor whose name and shape
    match, and of the class layer the rows of the stages the new model classifies. A cell of a group
    then starts as the single model restricted to its stages, and training specialises it from there."""

    def callback(trainer) -> None:
        own = trainer.model.state_dict()
        keep = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
        names = trainer.model.names
        rows = [classes.index(int(names[i].removeprefix("stage"))) for i in range(len(names))]
        for k in (HEAD + "weight", HEAD + "bias"):
            if k in state and k in own and k not in keep and state[k].shape[1:] == own[k].shape[1:]:
                keep[k] = state[k][rows]
        trainer.model.load_state_dict(keep, strict=False)
        trainer.ema.ema.load_state_dict(keep, strict=False)
        logger.info("started from the base model: %d of %d tensors (class rows %s)", len(keep), len(own), rows)

    return callback


def ultralytics_config_dir() -> Path:
    """``$XDG_CACHE_HOME/asmcheck/ultralytics`` (``~/.cache`` by default): ultralytics' settings and
    font. Not a temporary folder: ultralytics writes its settings again after training, and would
    recreate a removed one."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "asmcheck" / "ultralytics"


def _ultralytics_env(config_dir: Path) -> None:
    """Offline settings: no network probes, and a font where ultralytics looks for Arial.ttf."""
    os.environ["YOLO_OFFLINE"] = "1"
    os.environ["YOLO_CONFIG_DIR"] = str(config_dir)
    font = config_dir / "Ultralytics" / "Arial.ttf"
    if not font.exists():
        import matplotlib

        font.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf", font)


TASKS = {"classify": "yolov8n-cls.yaml", "detect": "yolov8s.yaml"}  # ultralytics' packaged model configurations


def training_defaults(mode: str, epochs: int | None, cell_images: str | None, from_single: bool = False) -> tuple[int, str | None]:
    """``epochs`` and ``cell_images`` as given, else the mode's defaults: a group's cells learn from
    all images (``"all"``) for 8 epochs, a single model (or the single model cells start from) 10."""
    if cell_images is not None and mode != "group":
        raise AsmcheckError(None, f"--cell-images {cell_images} chooses the images of a group's cells: use it with --mode group")
    if mode == "group":
        cell_images = "all" if cell_images is None else cell_images
        _check_cell_images(cell_images)
    return (DEFAULT_EPOCHS["single" if from_single else mode] if epochs is None else epochs), cell_images


def train_stage_models(
    sessions: Sequence[Path],
    out: Path,
    procedure: Procedure,
    mode: str = "group",
    val_sessions: int = 1,
    epochs: int | None = None,
    imgsz: int = 128,
    stride: int = 3,
    batch: int = 32,
    weights: Path | None = None,
    margin_m: float = ROI_MARGIN_M,
    height_m: float = ROI_HEIGHT_M,
    progress: Callable[[int, int], None] | None = None,
    task: str = "classify",
    device: str = "cpu",
    group_init: bool = False,
    cell_epochs: int = 3,
    base_model: Path | None = None,
    seed: int = 0,
    cell_images: str | None = None,
    sampling: str = "even",
) -> dict:
    """Build the datasets and train every cell; write ``out/model_<id>.pt`` and ``out/manifest.json``.

    The last ``val_sessions`` sessions are the validation set. ``task`` ``classify`` trains
    ``yolov8n-cls`` on fixture crops; ``detect`` trains ``yolov8s`` (the thesis's choice) on whole
    frames with a box around the workpiece labelled with the stage (needs known boxes: simulated
    sessions). A ``group`` with ``group_init`` first trains a single model over all stages for
    ``epochs`` and starts every cell from its weights for ``cell_epochs`` more: each cell then
    specialises features learnt from every stage's images, instead of learning from the third of
    them it covers, and (classify) its class layer starts from the single model's rows of its stages.
    ``base_model`` (a folder of a trained single classifier of the same task, size and crop box)
    is such a start without training it again. ``seed`` is ultralytics' training seed (training is
    deterministic for one seed; the spread between seeds is a measure of what a comparison can tell).
    ``cell_images`` (group) chooses what a cell learns from (:func:`cell_items`): ``neighbours``, only
    its stages' images (the thesis), or ``all`` (the default), also the other stages' as before or
    after it. ``sampling`` ``even`` (the default) takes every ``stride``-th frame of every stage,
    ``dense`` a stage shorter than the median stage more often (:func:`stage_strides`); by
    measurement dense helps a single model and not a group (README, assembly stages). ``epochs``
    defaults to :data:`DEFAULT_EPOCHS` of the mode: a group's cells with all images see 1.4 times
    the images per epoch, and 8 epochs keep the group within the 20-minute budget on a 2-core CPU
    (README, assembly stages).
    """
    if mode not in MODES:
        raise AsmcheckError(None, f"--mode {mode!r}: expected one of {', '.join(MODES)}")
    if task not in TASKS:
        raise AsmcheckError(None, f"--task {task!r}: expected one of {', '.join(TASKS)}")
    if sampling not in SAMPLING:
        raise AsmcheckError(None, f"--sampling {sampling!r}: expected one of {', '.join(SAMPLING)}")
    if imgsz < 64:
        raise AsmcheckError(None, f"--imgsz {imgsz}: at least 64 (ultralytics' BatchNorm needs it for small final batches)")
    if len(sessions) <= val_sessions:
        raise AsmcheckError(None, f"need more than {val_sessions} session(s): the last {val_sessions} validate, the others train")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise AsmcheckError(out, "already exists and is not empty (nothing was overwritten)")
    if base_model is not None and mode != "group":
        raise AsmcheckError(None, "--base-model starts the cells of a group: use it with --mode group")
    epochs, cell_images = training_defaults(mode, epochs, cell_images, from_single=group_init or base_model is not None)
    if base_model is not None and group_init:
        raise AsmcheckError(None, "--from-single trains the model the cells start from, --base-model names one: use one of them")
    n_stages = len(procedure.stages)
    given = None if base_model is None else _load_base(Path(base_model), task, imgsz, margin_m, height_m, n_stages)
    plan = cells(n_stages, mode)
    train_s = [s for p in sessions[:-val_sessions] for s in session_samples(p, stride, n_stages, sampling)]
    val_s = [s for p in sessions[-val_sessions:] for s in session_samples(p, stride, n_stages, sampling)]
    if task == "detect" and not any(s.box is not None for s in train_s):
        raise AsmcheckError(None, "--task detect needs workpiece boxes, which only simulated sessions have; use --task classify")
    out.mkdir(parents=True, exist_ok=True)
    manifest = {
        "task": task,
        "mode": mode,
        "imgsz": imgsz,
        "stages": n_stages,
        "base": TASKS[task],
        "roi": {"margin_m": margin_m, "height_m": height_m},
        "augment": AUGMENT,
        "cells": {},
        "sessions": [str(s) for s in sessions],
        "seed": seed,
        "cell_images": cell_images,
        "sampling": {"stride": stride, "short_stages": sampling},
    }
    with tempfile.TemporaryDirectory(prefix="asmcheck-stages-") as tmp:
        tmp = Path(tmp)
        _ultralytics_env(ultralytics_config_dir())
        written = {
            split: write_images(items, tmp / "all" / split, imgsz, procedure, margin_m, height_m, task) for split, items in (("train", train_s), ("val", val_s))
        }
        import torch
        from ultralytics import YOLO

        def fit(name: str, stages: list[int], n_epochs: int, init: dict | None, images: str = "neighbours"):
            data = tmp / name
            mine = {split: cell_items(items, stages, images) for split, items in written.items()}
            own = {st: sum(1 for _, stage, _ in written["train"] if stage == st) for st in stages}
            if min(own.values()) == 0:
                raise AsmcheckError(None, f"{name}: no training images of stage(s) {[s for s, n in own.items() if n == 0]}; add sessions that show them")
            counts = {st: sum(1 for _, stage, _ in mine["train"] if stage == st) for st in stages}
            if task == "classify":
                for split, items in mine.items():
                    for st in stages:
                        (data / split / f"stage{st}").mkdir(parents=True, exist_ok=True)
                    for f, stage, _ in items:
                        os.link(f, data / split / f"stage{stage}" / f.name)
                _balance(data / "train", max(counts.values()))
                target = str(data)
            else:
                target = str(_detection_cell(data, stages, mine))
            model = YOLO(str(weights) if weights is not None else TASKS[task])
            if init is not None:
                model.add_callback("on_pretrain_routine_end", _start_from(*init))
            t0 = time.perf_counter()
            result = model.train(
                data=target, epochs=n_epochs, imgsz=imgsz, batch=batch, device=device, amp=device != "cpu", workers=0, project=str(tmp / "runs"),
                name=name, exist_ok=True, plots=False, verbose=False, pretrained=weights is not None, seed=seed, deterministic=True, **AUGMENT,
            )  # fmt: skip
            seconds = time.perf_counter() - t0
            classes = [int(model.model.names[i].removeprefix("stage")) for i in range(len(model.model.names))]
            metric = {"val_top1": float(getattr(result, "top1", float("nan")))} if task == "classify" else {"val_map50": float(result.box.map50)}
            info = {
                "stages": stages,
                "classes": classes,
                "train_images": counts,
                "other_stage_images": sum(counts.values()) - sum(own.values()),
                **metric,
                "epochs": n_epochs,
                "train_seconds": seconds,
                "seconds_per_epoch": seconds / n_epochs,
            }
            return model.model.float().state_dict(), info

        base = given
        if given is not None:
            manifest["base_model"] = {"folder": str(base_model), "note": "a trained single model; every cell starts from its weights"}
        elif mode == "group" and group_init:
            state, info = fit("base", list(range(1, n_stages + 1)), epochs, None)
            base = (state, info["classes"])
            manifest["base_model"] = {**info, "note": "a single model over all stages; every cell starts from its weights"}
        for done, (cell, stages) in enumerate(plan.items()):
            images = cell_images if mode == "group" else "neighbours"  # a single model's one cell covers every stage
            state, info = fit(f"cell{cell}", stages, cell_epochs if base is not None else epochs, base, images)
            torch.save(state, out / f"model_{cell}.pt")
            manifest["cells"][str(cell)] = {**info, "file": f"model_{cell}.pt"}
            if progress is not None:
                progress(done + 1, len(plan))
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    return manifest


def _load_base(folder: Path, task: str, imgsz: int, margin_m: float, height_m: float, n_stages: int) -> tuple[dict, list[int]]:
    """The state dict and class stages of a trained single model that group cells start from; it must
    see what they see (task, input size, crop box, stages)."""
    import torch

    path = folder / MANIFEST
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise AsmcheckError(path, f"cannot be read as a model manifest ({e}): --base-model needs a folder from `asmcheck train stages --mode single`") from None
    want = {"mode": "single", "task": task, "imgsz": imgsz, "stages": n_stages, "roi": {"margin_m": margin_m, "height_m": height_m}}
    wrong = [f"{k} {m.get(k)!r} (expected {v!r})" for k, v in want.items() if m.get(k) != v]
    if wrong:
        raise AsmcheckError(path, "--base-model does not match this training: " + ", ".join(wrong))
    try:
        info = m["cells"]["0"]
        classes = [int(c) for c in info["classes"]]
        state = torch.load(folder / info["file"], map_location="cpu", weights_only=True)
    except (KeyError, TypeError, ValueError) as e:
        raise AsmcheckError(path, f"does not describe a single model's weights ({type(e).__name__}: {e})") from None
    except (OSError, RuntimeError, pickle.UnpicklingError) as e:
        raise AsmcheckError(folder / info["file"], f"cannot be loaded as weights ({e})") from None
    return state, classes


class StageModels:
    """A trained single model or group, loaded for batched prediction (classification or detection)."""

    def __init__(self, folder: Path) -> None:
        import torch
        from ultralytics.nn.tasks import ClassificationModel, DetectionModel

        logging.getLogger("ultralytics").setLevel(logging.WARNING)  # it announces every model it builds (set after its import configures it)

        folder = Path(folder)
        path = folder / MANIFEST
        try:
            self.manifest = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise AsmcheckError(path, "missing: not a folder written by `asmcheck train stages`") from None
        self.imgsz = int(self.manifest["imgsz"])
        if "roi" not in self.manifest:
            raise AsmcheckError(path, "has no crop box ('roi'): written by an older asmcheck; train the models again")
        self.margin_m = float(self.manifest["roi"]["margin_m"])
        self.height_m = float(self.manifest["roi"]["height_m"])
        self.mode = self.manifest["mode"]
        self.n_stages = int(self.manifest["stages"])
        self.task = self.manifest["task"]
        if self.task not in TASKS:
            raise AsmcheckError(path, f"task {self.task!r}: expected one of {', '.join(TASKS)}")
        build = ClassificationModel if self.task == "classify" else DetectionModel
        self.models: dict[int, tuple[object, list[int]]] = {}
        for cell, info in self.manifest["cells"].items():
            net = build(self.manifest["base"], nc=len(info["classes"]), verbose=False)
            state = torch.load(folder / info["file"], map_location="cpu", weights_only=True)
            net.load_state_dict(state)
            net.eval()
            self.models[int(cell)] = (net, info["classes"])

    def roi(self, camera: Camera, procedure: Procedure) -> tuple[int, int, int, int]:
        """The crop box of the classifiers, for ``camera``."""
        return fixture_roi(camera, procedure, self.margin_m, self.height_m)

    def prepare(self, frame: np.ndarray, camera: Camera, procedure: Procedure) -> np.ndarray:
        """The ``(S, S, 3)`` model input of one BGR frame: the fixture crop (classify) or the letterboxed frame (detect)."""
        if self.task == "classify":
            return crop(frame, self.roi(camera, procedure), self.imgsz)
        return letterbox(frame, self.imgsz)

    def scores(self, cell: int, images: np.ndarray, tta: str) -> np.ndarray:
        """Run one cell's model on ``(N, S, S, 3)`` BGR uint8 inputs: ``(N, n_stages)`` per-stage
        probabilities (column ``s - 1`` is stage ``s``; 0 for the stages the cell does not know).

        Classification: the softmax. Detection: each class's most confident box (one workpiece per
        view), normalised to sum 1 over the cell's classes.

        ``tta`` (``settings.stages.tta``): ``flip``, the mean of the probabilities of the inputs and
        of their left-right mirror images, run as a second batch of ``N`` (on a CPU one batch of
        ``2N`` takes longer than two of ``N``; the models were trained with mirrored inputs,
        ``AUGMENT["fliplr"]``); ``none``, the inputs alone.
        """
        if tta not in TTA:
            raise ValueError(f"tta: expected one of {', '.join(TTA)}, got {tta!r}")
        net, classes = self.models[cell]
        out = self._forward(net, images)
        if tta == "flip":
            out = 0.5 * (out + self._forward(net, images[:, :, ::-1]))
        probs = np.zeros((len(images), self.n_stages))
        probs[:, np.asarray(classes) - 1] = out
        return probs

    def _forward(self, net: torch.nn.Module, images: np.ndarray) -> np.ndarray:
        """``(N, classes)`` probabilities of one network on ``(N, S, S, 3)`` BGR uint8 inputs (:meth:`scores`)."""
        import torch

        x = torch.from_numpy(np.ascontiguousarray(images[..., ::-1].transpose(0, 3, 1, 2))).float() / 255.0
        with torch.no_grad():
            out = net(x)[0].numpy()
        if self.task == "detect":
            best = out[:, 4:, :].max(axis=2)  # (N, classes): sigmoid score of each class's best box
            out = best / np.maximum(best.sum(axis=1, keepdims=True), np.finfo(np.float32).tiny)
        return out

    def predict(self, cell: int, images: np.ndarray, tta: str) -> tuple[np.ndarray, np.ndarray]:
        """Run one cell's model on ``(N, S, S, 3)`` BGR uint8 inputs: stage ``(N,)`` and its probability ``(N,)`` (:meth:`scores`)."""
        probs = self.scores(cell, images, tta)
        best = probs.argmax(axis=1)
        return best + 1, probs[np.arange(len(best)), best]
