"""Calibrate caliscope's ChArUco videos at several frame counts and compare each rig with caliscope's own.

    python tools/calib_sweep.py [--frames 40,45,50,57] [--loss soft_l1] [--max-speed PX] [--reference-intrinsics]
        [--fix-principal-point] [--refine-intrinsics free|prior [--prior-scale S]] [--timing recorded|camera|free [--tau-sigma F]]
        [--shift CAMERA:K]

The board is found once in every frame of the four videos; each frame count then samples its
frames as ``asmcheck calibrate --frames N`` does and runs the intrinsics and the extrinsics (the
pairwise initialisation and the joint bundle adjustment). One line per frame count: the largest
focal-length difference and the six baselines' differences against ``camera_array.toml``, in percent,
each camera's joint reprojection RMS (px) with its number of synchronised captures, and the
standard deviation of each camera's single-camera focal length (``cv2.calibrateCameraExtended``), % of f.

``--max-speed PX`` leaves out of the extrinsics every frame set where the board moves faster than
PX pixels per video frame in one of its views (the median corner displacement to the nearest
sampled frame, divided by the frame gap): the cameras' frames were taken up to 13 ms apart.
``--reference-intrinsics`` replaces the intrinsics by caliscope's, to measure the extrinsics alone.
``--shift CAMERA:K`` pairs CAMERA's video frame ``k + K`` with the other videos' frame ``k`` (the
frame counts then sample ``k``).

Variants of the product's steps, measured and not adopted (docs/experiments.md):

- ``--fix-principal-point``: each camera's intrinsics fitted again from the same views with the
  principal point fixed at the image centre (``CALIB_FIX_PRINCIPAL_POINT``).
- ``--refine-intrinsics free|prior`` and ``--timing recorded|camera|free``: after the product's joint
  adjustment, a second adjustment (hand-written in this tool: the radial model's projection in numpy)
  that also refines each camera's f, cx, cy, k1, k2 (``prior``: regularised towards the
  single-camera values, residual ``S x (p - p0) / sigma`` with sigma from
  ``cv2.calibrateCameraExtended``'s ``stdDeviationsIntrinsics``) and/or moves each view's board
  pose along the board's motion (the central difference of the neighbouring captures' board poses)
  by the view's time offset in frames: ``recorded`` from caliscope's ``timestamps.csv`` (the
  camera's frame_time minus the frame set's mean), ``camera`` one free offset per camera (cam_0's
  is 0: a latency of each webcam), ``free`` one offset per view with a Gaussian prior of
  ``--tau-sigma`` frames.
"""

from __future__ import annotations

import argparse
import copy
import csv
import os
from itertools import combinations
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from analysis.calibration.boards import CalibSettings, Detection, detect_all, reject_blurred
from analysis.calibration.captures import find_videos
from analysis.calibration.charuco import CharucoSpec
from analysis.calibration.extrinsics import ExtrinsicsResult, calibrate_extrinsics, shared_captures
from analysis.calibration.intrinsics import IntrinsicsResult, calibrate_intrinsics
from recorder.rig_formats import rig_from_caliscope

DATA = Path(os.environ.get("ASMCHECK_SHARED_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data")) / "calibration" / "caliscope_charuco_4cam"
SETTINGS = CalibSettings(square_mm=54, model="radial", charuco=CharucoSpec(4, 5, 54, 40.5, "DICT_4X4_1000", inverted=True))
RADIAL_FLAGS = cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_USE_INTRINSIC_GUESS
CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)


def board_speed(dets: dict[str, list[Detection]]) -> dict[str, float]:
    """Capture -> the fastest of its views' board motion, px per video frame."""
    out: dict[str, float] = {}
    for views in dets.values():
        found = sorted((d for d in views if d.corners is not None), key=lambda d: d.frame)
        for i, d in enumerate(found):
            speeds = []
            for e in found[max(0, i - 1) : i] + found[i + 1 : i + 2]:
                _, ia, ib = np.intersect1d(d.corner_ids, e.corner_ids, return_indices=True)
                if len(ia) >= 4:
                    speeds.append(float(np.median(np.linalg.norm(d.corners[ia] - e.corners[ib], axis=1))) / abs(e.frame - d.frame))
            if speeds:
                out[d.capture] = max(out.get(d.capture, 0.0), min(speeds))
    return out


def refit_radial(views: list[Detection], result: IntrinsicsResult, fix_principal_point: bool) -> np.ndarray:
    """``stdDeviationsIntrinsics`` of the radial model on the views the product kept (its K as the
    start); with ``fix_principal_point`` the fit with the principal point at the image centre replaces ``result``'s."""
    use = [d for d in views if d.usable]
    obj = SETTINGS.object_points()
    K0 = result.K.copy()
    flags = RADIAL_FLAGS
    if fix_principal_point:
        w, h = result.image_size
        K0[0, 2], K0[1, 2] = (w - 1) / 2, (h - 1) / 2
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    rms, K, dist, *_, std, _, _ = cv2.calibrateCameraExtended(
        [obj[d.corner_ids] for d in use], [d.corners.astype(np.float32) for d in use], result.image_size, K0, result.dist.copy(), flags=flags, criteria=CRITERIA
    )
    if fix_principal_point:
        result.K, result.dist, result.rms_px = K, dist.ravel(), float(rms)
    return std.ravel()


def frame_times(names: list[str]) -> dict[str, np.ndarray]:
    """Camera -> frame_time (s) of each video frame, from caliscope's ``timestamps.csv`` (rows of sync_index, cam_id, frame_time)."""
    rows: dict[str, list[tuple[int, float]]] = {c: [] for c in names}
    with open(DATA / "calibration" / "extrinsic" / "timestamps.csv", newline="") as f:
        for r in csv.DictReader(f):
            rows[f"cam_{r['cam_id']}"].append((int(r["sync_index"]), float(r["frame_time"])))
    return {c: np.array([t for _, t in sorted(v)]) for c, v in rows.items()}


def project(X: np.ndarray, rv: np.ndarray, t: np.ndarray, intr: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """Pixels ``(N, 2)`` of world points ``X (N, 3)`` m; per point the camera's rotation vector and
    translation ``(N, 3)``, ``intr (N, 5)`` f cx cy k1 k2, ``fixed (N, 4)`` p1 p2 k3 fy/fx (OpenCV's model)."""
    x = Rotation.from_rotvec(rv).apply(X) + t
    a, b = x[:, 0] / x[:, 2], x[:, 1] / x[:, 2]
    r2 = a * a + b * b
    d = 1 + intr[:, 3] * r2 + intr[:, 4] * r2**2 + fixed[:, 2] * r2**3
    xd = a * d + 2 * fixed[:, 0] * a * b + fixed[:, 1] * (r2 + 2 * a * a)
    yd = b * d + fixed[:, 0] * (r2 + 2 * b * b) + 2 * fixed[:, 1] * a * b
    return np.column_stack([intr[:, 0] * xd + intr[:, 1], intr[:, 0] * fixed[:, 3] * yd + intr[:, 2]])


def adjust_again(
    dets: dict[str, list[Detection]], intr: dict[str, IntrinsicsResult], std: dict[str, np.ndarray], ext: ExtrinsicsResult, args: argparse.Namespace
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict[str, float]]:
    """The second joint adjustment of ``--refine-intrinsics`` / ``--timing``, started from the product's;
    updates ``intr`` in place and returns the cameras' R, t and joint RMS (px)."""
    names = list(intr)
    shared = shared_captures(dets)
    captures = sorted(shared, key=int)
    obs = [(ci, bi, *shared[k][c]) for bi, k in enumerate(captures) for ci, c in enumerate(names) if c in shared[k]]
    nc, nb, no = len(names), len(captures), len(obs)
    p_board, p_intr = 6 * nc, 6 * nc + 6 * nb
    p_tau = p_intr + (5 * nc if args.refine_intrinsics else 0)
    ntau = {"free": no, "camera": nc - 1}.get(args.timing, 0)
    x0 = np.zeros(p_tau + ntau)
    for i, c in enumerate(names):
        x0[6 * i : 6 * i + 6] = np.r_[cv2.Rodrigues(ext.R[c])[0].ravel(), ext.t[c]]
    for bi, k in enumerate(captures):
        x0[p_board + 6 * bi : p_board + 6 * bi + 6] = np.r_[cv2.Rodrigues(ext.board_poses[k][0])[0].ravel(), ext.board_poses[k][1]]
    i0 = np.array([[r.K[0, 0], r.K[0, 2], r.K[1, 2], r.dist[0], r.dist[1]] for r in intr.values()])
    x0[p_intr:p_tau] = i0.ravel()[: p_tau - p_intr]
    sigma = np.array([std[c][[1, 2, 3, 4, 5]] for c in names])  # fy cx cy k1 k2 (fx follows fy at a fixed aspect ratio)
    fixed = np.array([[*np.r_[r.dist, np.zeros(5)][2:5], r.K[1, 1] / r.K[0, 0]] for r in intr.values()])
    obs_cam = np.array([o[0] for o in obs])
    cam_i = np.concatenate([[o[0]] * len(o[2]) for o in obs])
    board_i = np.concatenate([[o[1]] * len(o[2]) for o in obs])
    obs_i = np.concatenate([[j] * len(o[2]) for j, o in enumerate(obs)])
    X = np.concatenate([SETTINGS.object_points()[o[2]] for o in obs]).astype(float)
    uv = np.concatenate([o[3] for o in obs])
    frame = np.array([int(k) for k in captures], float)
    prev, nxt = np.r_[0, np.arange(nb - 1)], np.r_[np.arange(1, nb), nb - 1]
    recorded = np.zeros(no)
    if args.timing == "recorded":
        times = frame_times(names)
        period = float(np.median(np.diff(times[names[0]])))
        for j, (ci, bi, _, _) in enumerate(obs):
            k = int(captures[bi])
            recorded[j] = (times[names[ci]][k] - np.mean([times[c][k] for c in names])) / period

    def residuals(x: np.ndarray) -> np.ndarray:
        cams = x[: 6 * nc].reshape(nc, 6).copy()
        cams[0] = 0.0  # cam_0, the world camera
        boards = x[p_board:p_intr].reshape(nb, 6)
        ip = x[p_intr:p_tau].reshape(nc, 5) if args.refine_intrinsics else i0
        tau = {"free": x[p_tau:], "camera": np.r_[0.0, x[p_tau:]][obs_cam]}.get(args.timing, recorded)
        velocity = (boards[nxt] - boards[prev]) / np.maximum(frame[nxt] - frame[prev], 1)[:, None]
        pose = boards[board_i] + tau[obs_i, None] * velocity[board_i]
        world = Rotation.from_rotvec(pose[:, :3]).apply(X) + pose[:, 3:]
        out = [(project(world, cams[cam_i, :3], cams[cam_i, 3:], ip[cam_i], fixed[cam_i]) - uv).ravel()]
        if args.refine_intrinsics == "prior":
            out.append((args.prior_scale * (ip - i0) / sigma).ravel())
        if args.timing == "free":
            out.append(tau / args.tau_sigma)
        return np.concatenate(out)

    extra = (5 * nc if args.refine_intrinsics == "prior" else 0) + (no if args.timing == "free" else 0)
    sparsity = lil_matrix((2 * len(uv) + extra, x0.size), dtype=int)
    row = 0
    for j, (ci, bi, ids, _) in enumerate(obs):
        rows = slice(row, row + 2 * len(ids))
        sparsity[rows, 6 * ci : 6 * ci + 6] = 1
        for b in {bi, prev[bi], nxt[bi]} if args.timing else {bi}:
            sparsity[rows, p_board + 6 * b : p_board + 6 * b + 6] = 1
        if args.refine_intrinsics:
            sparsity[rows, p_intr + 5 * ci : p_intr + 5 * ci + 5] = 1
        if args.timing == "free":
            sparsity[rows, p_tau + j] = 1
        if args.timing == "camera" and ci > 0:
            sparsity[rows, p_tau + ci - 1] = 1
        row += 2 * len(ids)
    for col in list(range(p_intr, p_tau) if args.refine_intrinsics == "prior" else []) + list(range(p_tau, x0.size) if args.timing == "free" else []):
        sparsity[row, col] = 1
        row += 1
    fit = least_squares(residuals, x0, jac_sparsity=sparsity, loss=args.loss, f_scale=1.0, x_scale="jac", method="trf", max_nfev=300)
    cams = fit.x[: 6 * nc].reshape(nc, 6).copy()
    cams[0] = 0.0
    res = fit.fun[: 2 * len(uv)].reshape(-1, 2)
    for i, r in enumerate(intr.values()):
        f, cx, cy, k1, k2 = fit.x[p_intr + 5 * i : p_intr + 5 * i + 5] if args.refine_intrinsics else i0[i]
        r.K = np.array([[f, 0, cx], [0, f * fixed[i, 3], cy], [0, 0, 1]])
        r.dist = np.r_[k1, k2, r.dist[2:]]
    R = {c: cv2.Rodrigues(cams[i, :3])[0] for i, c in enumerate(names)}
    t = {c: cams[i, 3:] for i, c in enumerate(names)}
    rms = {c: float(np.sqrt(np.mean(np.sum(res[cam_i == i] ** 2, axis=1)))) for i, c in enumerate(names)}
    return R, t, rms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", default="40,45,50,57")
    ap.add_argument("--loss", default="soft_l1", choices=["linear", "huber", "soft_l1", "cauchy"])
    ap.add_argument("--max-speed", type=float)
    ap.add_argument("--reference-intrinsics", action="store_true")
    ap.add_argument("--fix-principal-point", action="store_true")
    ap.add_argument("--refine-intrinsics", choices=["free", "prior"])
    ap.add_argument("--prior-scale", type=float, default=1.0)
    ap.add_argument("--timing", choices=["recorded", "camera", "free"])
    ap.add_argument("--tau-sigma", type=float, default=0.1)
    ap.add_argument("--shift", action="append", default=[], metavar="CAMERA:K")
    args = ap.parse_args()
    shift = {cam: int(k) for cam, k in (v.split(":") for v in args.shift)}
    ref = rig_from_caliscope(DATA / "camera_array.toml")
    found = find_videos(DATA / "calibration" / "extrinsic", 10**6)
    every, sizes = detect_all(found.views, SETTINGS, found.total)
    frames = max(d.frame for views in every.values() for d in views) + 1
    for n in (int(v) for v in args.frames.split(",")):
        wanted = set(np.unique(np.linspace(0, frames - 1, min(n, frames)).round().astype(int)).tolist())
        dets = {c: [copy.copy(d) for d in views if d.frame - shift.get(c, 0) in wanted] for c, views in every.items()}
        for cam, k in shift.items():
            for d in dets[cam]:
                d.capture = str(d.frame - k)
        speed = board_speed(dets)
        intr, std = {}, {}
        for cam, views in dets.items():
            reject_blurred(views, SETTINGS.blur_ratio, SETTINGS.min_images)
            intr[cam] = calibrate_intrinsics(views, sizes[cam], SETTINGS)
            std[cam] = refit_radial(views, intr[cam], args.fix_principal_point)
            if args.reference_intrinsics:
                intr[cam].K, intr[cam].dist = ref[cam].K.copy(), np.array(ref[cam].dist, float)
        if args.max_speed is not None:
            for views in dets.values():
                for d in views:
                    if d.usable and speed.get(d.capture, 0.0) > args.max_speed:
                        d.rejected = f"board moves {speed[d.capture]:.1f} px per frame"
        ext = calibrate_extrinsics(dets, intr, "cam_0", SETTINGS, loss=args.loss)
        R, t, joint = (ext.R, ext.t, ext.ba_rms_px) if not (args.refine_intrinsics or args.timing) else adjust_again(dets, intr, std, ext, args)
        focal = max(abs(100 * (intr[c].K[i, i] / ref[c].K[i, i] - 1)) for c in intr for i in (0, 1))
        centre = {c: -R[c].T @ t[c] for c in intr}
        base = [100 * (np.linalg.norm(centre[a] - centre[b]) / np.linalg.norm(ref[a].center_world - ref[b].center_world) - 1) for a, b in combinations(intr, 2)]
        rms = " ".join(f"{c} {joint[c]:.2f} px/{ext.captures_used[c]}" for c in intr)
        pairs = " ".join(f"{a[-1]}-{b[-1]} {v:+.2f}%" for (a, b), v in zip(combinations(intr, 2), base))
        sigma = " ".join(f"{c[-1]} {100 * std[c][1] / intr[c].K[1, 1]:.1f}%" for c in intr)
        print(f"{n} frames: focal {focal:.2f}%, baselines {max(map(abs, base)):.2f}% ({pairs}); joint {rms}; single-camera f sigma {sigma}", flush=True)


if __name__ == "__main__":
    main()
