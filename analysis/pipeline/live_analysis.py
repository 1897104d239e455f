"""Live analysis during recording (``asmcheck record --live``): the analysis steps on a decimated stream.

The recorder hands this observer the newest frame of every camera a few times per second. It runs
the same pieces as ``asmcheck analyze``: MediaPipe's hand landmarker per view (VIDEO mode), the
batched fusion of the palm joints into 3D, the work-area test of the actions step, and, where stage
models are given, the stage of every view as the stages step reads it (the active cell, or the vote
of the cells around it) with the consensus rule and the stability filter of the stages step
(``n_stable`` scaled to the decimated rate). Its triggers ("the hand entered area a", "the stage
became k") move the operator's prompts on.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from analysis.hands.fusion import fuse_points
from analysis.hands.hand_model import resolve
from analysis.hands.keypoints2d import open_landmarker
from analysis.stages.inference import views_consensus, window_cells
from analysis.stages.timeline import StageFilter
from analysis.verdict.actions import PALM, in_area
from recorder.config import Procedure
from recorder.guidance import Trigger
from recorder.rig import Rig

logger = logging.getLogger(__name__)


def palm_area(procedure: Procedure, palm_m: np.ndarray) -> int | None:
    """The work area whose box holds the palm centre ``(3,)`` metres, world frame (``None``: none or NaN)."""
    if not np.all(np.isfinite(palm_m)):
        return None
    for area in procedure.areas:
        if in_area(palm_m[None], area)[0]:
            return area.id
    return None


class LiveAnalysis:
    """Recorder observer: hand-in-area and stage triggers from decimated frame sets.

    Parameters
    ----------
    rig, procedure
        Cameras (the world camera first) and the areas, stages and settings.
    stage_models
        Folder written by ``asmcheck train stages``; ``None``: no live stage.
    tap_fps, fps
        The decimated rate the recorder calls at, and the cameras' rate (scales ``n_stable``).
    hand_model
        MediaPipe bundle (default: resolved as ``asmcheck analyze`` does).
    """

    def __init__(
        self, rig: Rig, procedure: Procedure, stage_models: Path | None = None, tap_fps: float = 5.0, fps: float = 30.0, hand_model: Path | None = None
    ) -> None:
        self.rig = rig
        self.procedure = procedure
        settings = procedure.settings
        model = str(resolve(hand_model).path)
        self.landmarkers = {}
        for cam in rig:
            self.landmarkers[cam.name] = open_landmarker(settings.keypoints, model, max_hands=1)
        self.models = None
        self.filter = None
        if stage_models is not None:
            from analysis.stages.models import StageModels

            self.models = StageModels(stage_models)
            n_stable = max(2, round(settings.stages.n_stable * tap_fps / fps))
            self.filter = StageFilter(n_stable, self.models.mode, settings.stages.tolerance)
        self.area: int | None = None
        self._t0: int | None = None
        self._last_ms = -1

    def hand_px(self, images: Mapping[str, np.ndarray], t_ms: int) -> np.ndarray:
        """``(V, 21, 2)`` px of the first detected hand per view (NaN where none)."""
        import mediapipe as mp

        out = np.full((len(self.rig), 21, 2), np.nan)
        for v, cam in enumerate(self.rig):
            image = images.get(cam.name)
            if image is None:
                continue
            frame = mp.Image(image_format=mp.ImageFormat.SRGB, data=np.ascontiguousarray(image[..., ::-1]))
            result = self.landmarkers[cam.name].detect_for_video(frame, t_ms)
            if result.hand_landmarks:
                out[v] = [[p.x * cam.width, p.y * cam.height] for p in result.hand_landmarks[0]]
        return out

    def stage_consensus(self, images: Mapping[str, np.ndarray]) -> int | None:
        """The consensus over the views present (``None``: none) of what is read for the active stage
        (``settings.stages.combine``: the active cell, or the vote of the cells around it)."""
        assert self.models is not None and self.filter is not None
        cams = [cam for cam in self.rig if cam.name in images]
        if not cams:
            return None
        inputs = np.stack([self.models.prepare(images[cam.name], cam, self.procedure) for cam in cams])
        k, combine, tta = self.filter.state, self.procedure.settings.stages.combine, self.procedure.settings.stages.tta
        probs = {c: self.models.scores(c, inputs, tta)[:, None] for c in window_cells(self.models, k, combine)}  # (V, 1, n_stages)
        cons = views_consensus(k, probs, np.ones((len(cams), 1), bool), self.procedure.settings.stages.consensus, combine)
        return None if np.ma.getmaskarray(cons)[0] else int(cons[0])

    def on_frame_set(self, host_time_ns: int, images: Mapping[str, np.ndarray]) -> Sequence[Trigger]:
        """Triggers from the newest frames: the hand entering an area, a confirmed stage change."""
        if self._t0 is None:
            self._t0 = host_time_ns
        t_ms = max(self._last_ms + 1, (host_time_ns - self._t0) // 1_000_000)  # VIDEO mode needs increasing times
        self._last_ms = t_ms
        colour = {name: img for name, img in images.items() if img.ndim == 3}
        triggers: list[Trigger] = []
        px = self.hand_px(colour, int(t_ms))
        palm = px[:, PALM]  # (V, 5, 2)
        if np.sum(np.all(np.isfinite(palm[:, 0]), axis=1)) >= 2:
            fused = fuse_points(self.rig, palm, None)
            area = palm_area(self.procedure, np.nanmean(fused.X, axis=0))
            if area is not None and area != self.area:
                triggers.append(Trigger("area", area))
            self.area = area
        if self.filter is not None:
            step = self.filter.step(self.stage_consensus(colour))
            if step is not None:
                triggers.append(Trigger("stage", step[1]))
        return triggers

    def on_event(self, record: Mapping[str, Any]) -> None:
        """Events do not change the live analysis."""

    def close(self) -> None:
        """Release the landmarkers."""
        for landmarker in self.landmarkers.values():
            landmarker.close()
        self.landmarkers = {}


__all__ = ["LiveAnalysis", "palm_area"]
