"""Camera poses in the world frame: stereo calibration against the world camera, then a joint bundle adjustment (soft-L1)."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from analysis.calibration.boards import CalibSettings, Detection
from analysis.calibration.intrinsics import IntrinsicsResult
from recorder.errors import CalibrationError


@dataclass
class ExtrinsicsResult:
    """Poses of every camera in the world frame, with their quality."""

    R: dict[str, np.ndarray]
    t: dict[str, np.ndarray]
    stereo_rms_px: dict[str, float]
    ba_rms_px: dict[str, float]
    captures_used: dict[str, int]
    board_poses: dict[str, tuple[np.ndarray, np.ndarray]]
    warnings: list[str] = field(default_factory=list)


def calibrate_extrinsics(dets: dict[str, list[Detection]], intr: dict[str, IntrinsicsResult], world: str, settings: CalibSettings) -> ExtrinsicsResult:
    """Stereo-calibrate each camera against the world camera, then bundle-adjust everything jointly."""
    obj = settings.object_points()
    by_capture: dict[str, dict[str, np.ndarray]] = {}
    for cam, ds in dets.items():
        for d in ds:
            if d.usable:
                by_capture.setdefault(d.capture, {})[cam] = d.corners
    shared = {c: v for c, v in by_capture.items() if len(v) >= 2}
    R = {world: np.eye(3)}
    t = {world: np.zeros(3)}
    stereo_rms: dict[str, float] = {}
    for cam in intr:
        if cam == world:
            continue
        pairs = [v for v in shared.values() if world in v and cam in v]
        if len(pairs) < 3:
            raise CalibrationError(
                None, f"camera {cam!r} sees the board together with the world camera {world!r} in only {len(pairs)} synchronised captures (at least 3 needed)"
            )
        a, b = intr[world], intr[cam]
        rms, _, _, _, _, Rs, Ts, _, _ = cv2.stereoCalibrate(
            [obj] * len(pairs),
            [p[world].astype(np.float32) for p in pairs],
            [p[cam].astype(np.float32) for p in pairs],
            a.K,
            a.dist,
            b.K,
            b.dist,
            a.image_size,
            flags=cv2.CALIB_FIX_INTRINSIC,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10),
        )
        R[cam], t[cam] = Rs, Ts.ravel()
        stereo_rms[cam] = float(rms)
    # initial board poses: PnP in the first camera that sees the board, moved to the world frame
    names = list(intr)
    captures = sorted(shared)
    boards = {}
    for cap in captures:
        cam = world if world in shared[cap] else next(c for c in names if c in shared[cap])
        _, rvec, tvec = cv2.solvePnP(obj, shared[cap][cam], intr[cam].K, intr[cam].dist)
        Rb_c = cv2.Rodrigues(rvec)[0]
        Rb = R[cam].T @ Rb_c
        tb = R[cam].T @ (tvec.ravel() - t[cam])
        boards[cap] = (Rb, tb)
    movers = [c for c in names if c != world]
    x0 = np.concatenate(
        [np.concatenate([cv2.Rodrigues(R[c])[0].ravel(), t[c]]) for c in movers]
        + [np.concatenate([cv2.Rodrigues(boards[k][0])[0].ravel(), boards[k][1]]) for k in captures]
    )
    obs = [(ci, bi, shared[k][c]) for bi, k in enumerate(captures) for ci, c in enumerate(names) if c in shared[k]]
    n_move = len(movers)

    def unpack(x: np.ndarray, ci: int) -> tuple[np.ndarray, np.ndarray]:
        c = names[ci]
        if c == world:
            return np.zeros(3), np.zeros(3)
        m = movers.index(c)
        return x[6 * m : 6 * m + 3], x[6 * m + 3 : 6 * m + 6]

    def residuals(x: np.ndarray) -> np.ndarray:
        out = []
        for ci, bi, corners in obs:
            rc, tc = unpack(x, ci)
            off = 6 * (n_move + bi)
            Rb = cv2.Rodrigues(x[off : off + 3])[0]
            pts_world = obj @ Rb.T + x[off + 3 : off + 6]
            c = intr[names[ci]]
            proj, _ = cv2.projectPoints(pts_world, rc, tc, c.K, c.dist)
            out.append((proj.reshape(-1, 2) - corners).ravel())
        return np.concatenate(out)

    sparsity = lil_matrix((sum(2 * len(o[2]) for o in obs), x0.size), dtype=int)
    row = 0
    for ci, bi, corners in obs:
        n = 2 * len(corners)
        if names[ci] != world:
            m = movers.index(names[ci])
            sparsity[row : row + n, 6 * m : 6 * m + 6] = 1
        off = 6 * (n_move + bi)
        sparsity[row : row + n, off : off + 6] = 1
        row += n
    fit = least_squares(residuals, x0, jac_sparsity=sparsity, loss="soft_l1", f_scale=1.0, x_scale="jac", method="trf", max_nfev=200)
    res = fit.fun.reshape(-1, 2)
    ba_rms: dict[str, float] = {}
    used: dict[str, int] = {}
    row = 0
    per_cam: dict[str, list[np.ndarray]] = {c: [] for c in names}
    for ci, _, corners in obs:
        per_cam[names[ci]].append(res[row : row + len(corners)])
        row += len(corners)
    for c in names:
        r = np.concatenate(per_cam[c]) if per_cam[c] else np.zeros((0, 2))
        ba_rms[c] = float(np.sqrt(np.mean(np.sum(r**2, axis=1)))) if r.size else float("nan")
        used[c] = len(per_cam[c])
    for c in movers:
        rc, tc = unpack(fit.x, names.index(c))
        R[c], t[c] = cv2.Rodrigues(rc)[0], tc.copy()
    board_poses = {}
    for bi, k in enumerate(captures):
        off = 6 * (n_move + bi)
        board_poses[k] = (cv2.Rodrigues(fit.x[off : off + 3])[0], fit.x[off + 3 : off + 6].copy())
    result = ExtrinsicsResult(R, t, stereo_rms, ba_rms, used, board_poses)
    for c, v in ba_rms.items():
        if v > 1.0:
            result.warnings.append(f"{c}: joint reprojection RMS {v:.2f} px > 1 px")
    return result


__all__ = ["ExtrinsicsResult", "calibrate_extrinsics"]
