"""Training the assembly-stage models (thesis 3.2.3) from labelled sessions.

Train/val are split by session, never by frame (neighbouring frames are near-duplicates). Two modes:
``single``, one model over all stages; ``group``, one model per stage k over stages k-1, k, k+1 (two
at the ends; :func:`analysis.stages.model_files.cells`). Models are built from ultralytics' packaged
``yolov8n-cls.yaml`` (nothing is downloaded), trained offline on the CPU, and saved as plain state
dicts loaded with ``torch.load(weights_only=True)``; a group is one folder with ``manifest.json``
(read back by :class:`analysis.stages.models.StageModels`). Starting weights (``weights``, a base
model's folder) are read as tensors only and checked against the packaged network
(:mod:`analysis.stages.model_files`): no file of the user's reaches ultralytics' loader, which unpickles.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from analysis.stages.datasets import ROI_HEIGHT_M, ROI_MARGIN_M, balance_classes, cell_items, check_cell_images, detection_cell, write_images
from analysis.stages.labels import session_samples
from analysis.stages.model_files import MANIFEST, MODES, TASKS, cells, load_cell, read_manifest, starting_weights
from analysis.stages.ultralytics_env import set_ultralytics_env, start_from, ultralytics_config_dir
from recorder.config import Procedure
from recorder.errors import AsmcheckError

# Augmentation for fixture crops. ultralytics' ImageNet defaults hurt here: its random resized crop
# (half the area) and random erasing cut away the very part that tells two stages apart (a screw
# is a few pixels), and RandAugment's colour operations blur the part colours. Kept: flips, mild
# colour and brightness jitter (lighting varies between stations).
AUGMENT = {"scale": 0.0, "erasing": 0.0, "auto_augment": None, "hsv_h": 0.01, "hsv_s": 0.3, "hsv_v": 0.3, "fliplr": 0.5}
DEFAULT_EPOCHS = {"single": 10, "group": 8}  # group: its cells see 1.4 times the images per epoch (cell_images "all")


def training_defaults(mode: str, epochs: int | None, cell_images: str | None) -> tuple[int, str | None]:
    """``epochs`` and ``cell_images`` as given, else the mode's defaults: a group's cells learn from
    all images (``"all"``) for 8 epochs, a single model 10."""
    if cell_images is not None and mode != "group":
        raise AsmcheckError(None, f"--cell-images {cell_images} chooses the images of a group's cells: use it with --mode group")
    if mode == "group":
        cell_images = "all" if cell_images is None else cell_images
        check_cell_images(cell_images)
    return (DEFAULT_EPOCHS[mode] if epochs is None else epochs), cell_images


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
    cell_epochs: int = 3,
    base_model: Path | None = None,
    seed: int = 0,
    cell_images: str | None = None,
) -> dict:
    """Build the datasets and train every cell; write ``out/model_<id>.pt`` and ``out/manifest.json``.

    The last ``val_sessions`` sessions are the validation set. ``task`` ``classify`` trains
    ``yolov8n-cls`` on fixture crops; ``detect`` trains ``yolov8s`` (the thesis's choice) on whole
    frames with a box around the workpiece labelled with the stage (needs known boxes: simulated
    sessions). ``weights``: a state dict of the task's packaged network (``.safetensors``, or a ``.pt``
    that torch's weights-only loader reads) every model starts from, its class layer too where the
    number of classes is the model's (:func:`analysis.stages.model_files.starting_weights`). A
    ``group`` with ``base_model`` (a folder of a trained single classifier of the same task, size and
    crop box) starts every cell from its weights and trains it for
    ``cell_epochs``: each cell then specialises features learnt from every stage's images, and
    (classify) its class layer starts from the single model's rows of its stages. ``seed`` is ultralytics' training seed (training is
    deterministic for one seed; the spread between seeds is a measure of what a comparison can tell).
    ``cell_images`` (group) chooses what a cell learns from (:func:`cell_items`): ``neighbours``, only
    its stages' images (the thesis), or ``all`` (the default), also the other stages' as before or
    after it. Every ``stride``-th frame of every view is an image. ``epochs`` defaults to
    :data:`DEFAULT_EPOCHS` of the mode: a group's cells with all images see 1.4 times the images per
    epoch, and 8 epochs keep the group within 20 minutes on a 2-core x86 CPU
    (docs/experiments.md). ``progress(done, total)`` is called once the inputs are checked (0 done)
    and after every cell.
    """
    if mode not in MODES:
        raise AsmcheckError(None, f"--mode {mode!r}: expected one of {', '.join(MODES)}")
    if task not in TASKS:
        raise AsmcheckError(None, f"--task {task!r}: expected one of {', '.join(TASKS)}")
    if imgsz < 64:
        raise AsmcheckError(None, f"--imgsz {imgsz}: at least 64 (ultralytics' BatchNorm needs it for small final batches)")
    if len(sessions) <= val_sessions:
        raise AsmcheckError(None, f"need more than {val_sessions} session(s): the last {val_sessions} validate, the others train")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise AsmcheckError(out, "already exists and is not empty (nothing was overwritten)")
    if base_model is not None and mode != "group":
        raise AsmcheckError(None, "--base-model starts the cells of a group: use it with --mode group")
    epochs, cell_images = training_defaults(mode, epochs, cell_images)
    n_stages = len(procedure.stages)
    start = None if weights is None else starting_weights(Path(weights), task)
    given = None if base_model is None else _load_base(Path(base_model), task, imgsz, margin_m, height_m, n_stages)
    plan = cells(n_stages, mode)
    train_s = [s for p in sessions[:-val_sessions] for s in session_samples(p, stride, n_stages)]
    val_s = [s for p in sessions[-val_sessions:] for s in session_samples(p, stride, n_stages)]
    if task == "detect" and not any(s.box is not None for s in train_s):
        raise AsmcheckError(None, "--task detect needs workpiece boxes, which only simulated sessions have; use --task classify")
    if progress is not None:
        progress(0, len(plan))  # the inputs are checked: training starts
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
        "sampling": {"stride": stride},
    }
    with tempfile.TemporaryDirectory(prefix="asmcheck-stages-") as tmp:
        tmp = Path(tmp)
        set_ultralytics_env(ultralytics_config_dir())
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
                balance_classes(data / "train", max(counts.values()))
                target = str(data)
            else:
                target = str(detection_cell(data, stages, mine))
            model = YOLO(TASKS[task])  # the packaged configuration: never a user's file, which ultralytics would unpickle
            if start is not None:
                model.add_callback("on_pretrain_routine_end", start_from(start))
            if init is not None:
                model.add_callback("on_pretrain_routine_end", start_from(*init))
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
    see what they see (task, input size, crop box, stages). The folder is checked as any model folder
    (:func:`analysis.stages.model_files.read_manifest`)."""
    m = read_manifest(folder)
    want = {"mode": "single", "task": task, "imgsz": imgsz, "stages": n_stages, "roi": {"margin_m": margin_m, "height_m": height_m}}
    have = {"mode": m.mode, "task": m.task, "imgsz": m.imgsz, "stages": m.stages, "roi": m.roi.model_dump()}
    wrong = [f"{k} {have[k]!r} (expected {v!r})" for k, v in want.items() if have[k] != v]
    if wrong:
        raise AsmcheckError(folder / MANIFEST, "--base-model does not match this training: " + ", ".join(wrong))
    return load_cell(folder, m, 0).state_dict(), m.cells[0].classes
