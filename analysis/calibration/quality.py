"""Quality of a calibrated rig: boards triangulated from every view, their edge length and reprojection error."""

from __future__ import annotations

from typing import Any

import numpy as np

from analysis.calibration.boards import CalibSettings, Detection
from recorder.rig import Rig, project, undistort_points


def triangulate_views(rig: Rig, observations: dict[str, np.ndarray]) -> np.ndarray:
    """Linear (DLT) triangulation of ``(N, 2)`` px observations in two or more cameras -> ``(N, 3)`` m."""
    names = list(observations)
    n = len(next(iter(observations.values())))
    rows = []
    for name in names:
        cam = rig[name]
        xy = undistort_points(cam, observations[name])
        P = np.hstack([cam.R, cam.t[:, None]])
        rows.append((xy, P))
    out = np.empty((n, 3))
    for i in range(n):
        A = []
        for xy, P in rows:
            A.append(xy[i, 0] * P[2] - P[0])
            A.append(xy[i, 1] * P[2] - P[1])
        _, _, vt = np.linalg.svd(np.array(A))
        X = vt[-1]
        out[i] = X[:3] / X[3]
    return out


def board_quality(rig: Rig, dets: dict[str, list[Detection]], settings: CalibSettings) -> dict[str, Any]:
    """Edge-length error (mm) of boards triangulated from all views, and their reprojection error (px)."""
    by_capture: dict[str, dict[str, np.ndarray]] = {}
    for cam, ds in dets.items():
        for d in ds:
            if d.usable and cam in rig.names:
                by_capture.setdefault(d.capture, {})[cam] = d.corners
    cols, rows = settings.pattern
    edges, reproj = [], []
    n_sets = 0
    for views in by_capture.values():
        if len(views) < 2:
            continue
        n_sets += 1
        X = triangulate_views(rig, views).reshape(rows, cols, 3)
        edges.append(np.linalg.norm(np.diff(X, axis=1), axis=2).ravel())
        edges.append(np.linalg.norm(np.diff(X, axis=0), axis=2).ravel())
        for name, px in views.items():
            reproj.append(np.linalg.norm(project(rig[name], X.reshape(-1, 3)) - px, axis=1))
    if not n_sets:
        return {"captures": 0}
    e = np.concatenate(edges) * 1000.0
    r = np.concatenate(reproj)
    return {
        "captures": n_sets,
        "edge_mean_mm": float(e.mean()),
        "edge_mean_error_mm": float(np.mean(np.abs(e - settings.square_mm))),
        "edge_bias_mm": float(e.mean() - settings.square_mm),
        "triangulation_reprojection_rms_px": float(np.sqrt(np.mean(r**2))),
    }


__all__ = ["board_quality", "triangulate_views"]
