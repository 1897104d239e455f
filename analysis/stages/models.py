"""Assembly-stage models (thesis 3.2.3): the cells of a mode, and a trained folder loaded for prediction.

Two modes: ``single``, one model over all stages; ``group``, one model per stage k over stages
k-1, k, k+1 (two at the ends; :func:`cells`). A trained folder (:mod:`analysis.stages.training`)
holds ``manifest.json`` and one state dict per cell; :class:`StageModels` rebuilds the networks from
ultralytics' packaged configurations (:data:`TASKS`) and runs them on the fixture crops
(classification) or whole frames (detection) of :mod:`analysis.stages.datasets`.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from analysis.stages.datasets import crop, fixture_roi, letterbox
from recorder.config import Procedure
from recorder.errors import AsmcheckError
from recorder.rig import Camera

if TYPE_CHECKING:
    import torch

MANIFEST = "manifest.json"
MODES = ("single", "group")
TASKS = {"classify": "yolov8n-cls.yaml", "detect": "yolov8s.yaml"}  # ultralytics' packaged model configurations
TTA = ("flip", "none")  # test-time augmentation of :meth:`StageModels.scores`


def cells(n_stages: int, mode: str) -> dict[int, list[int]]:
    """Model id -> the stages it classifies: one model (id 0) over all, or per stage k its k-1, k, k+1."""
    if mode == "single":
        return {0: list(range(1, n_stages + 1))}
    return {k: [s for s in (k - 1, k, k + 1) if 1 <= s <= n_stages] for k in range(1, n_stages + 1)}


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
        ``"fliplr"`` of :data:`analysis.stages.training.AUGMENT`); ``none``, the inputs alone.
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
