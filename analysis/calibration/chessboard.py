"""Chessboard calibration of a multi-camera rig: intrinsics, extrinsics, joint refinement, report.

Input: a folder with one subfolder per camera (its name is the camera's name); files with the same
stem in several subfolders are one synchronised capture. Every image of a camera serves its
intrinsics; synchronised captures serve the extrinsics. The first camera (alphabetically, or
``world``) is the world frame.

Steps, all measured in the report:

1. detect corners (``findChessboardCorners`` + sub-pixel refinement, ``findChessboardCornersSB``
   as fallback) and put them in one canonical order (a board can be found from either end);
2. curate: reject failed detections, blurred images (variance of the Laplacian over the board
   below ``blur_ratio`` x the camera's median) and, iteratively, per-image reprojection outliers,
   never below ``min_images``;
3. intrinsics per camera (``cv2.calibrateCamera``, standard or rational model);
4. extrinsics of each camera relative to the world camera (``cv2.stereoCalibrate`` with fixed
   intrinsics), then a joint bundle adjustment of all camera poses and board poses
   (``scipy.optimize.least_squares``, soft-L1 loss);
5. quality: RMS per camera, extrinsic RMS, board edge-length error and corner triangulation error.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from recorder.errors import CalibrationError
from recorder.rig import Camera, Rig, project, undistort_points

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
_SUBPIX = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)


@dataclass(frozen=True)
class CalibSettings:
    """Calibration options (``asmcheck calibrate`` flags)."""

    pattern: tuple[int, int] = (9, 6)
    square_mm: float = 25.0
    model: str = "standard"  # "standard" (k1 k2 p1 p2 k3) | "rational" (8 coefficients)
    min_images: int = 8
    blur_ratio: float = 0.35
    outlier_px: float = 1.0
    world: str | None = None
    rgbd: tuple[str, ...] = ("kinect",)
    intrinsics_only: bool = False

    def __post_init__(self) -> None:
        if self.model not in ("standard", "rational"):
            raise CalibrationError(None, f"--model {self.model!r}: expected 'standard' or 'rational'")
        if self.square_mm <= 0:
            raise CalibrationError(None, f"--square-mm {self.square_mm:g}: expected a positive size")
        if self.min_images < 3:
            raise CalibrationError(None, f"--min-images {self.min_images}: expected at least 3")

    def object_points(self) -> np.ndarray:
        """``(N, 3)`` float32 board corners in the board frame, metres (row-major, as OpenCV detects)."""
        cols, rows = self.pattern
        j, i = np.mgrid[0:rows, 0:cols]
        s = self.square_mm / 1000.0
        return np.column_stack([i.ravel() * s, j.ravel() * s, np.zeros(i.size)]).astype(np.float32)


@dataclass
class Detection:
    """One image of one camera and what was found in it."""

    camera: str
    path: Path
    capture: str
    corners: np.ndarray | None = None  # (N, 2) px, canonical order
    method: str = ""
    sharpness: float = float("nan")
    flipped: bool = False
    rejected: str = ""  # empty = in use

    @property
    def usable(self) -> bool:
        return self.corners is not None and not self.rejected


# --- detection --------------------------------------------------------------------------------


def detect_corners(gray: np.ndarray, pattern: tuple[int, int]) -> tuple[np.ndarray | None, str]:
    """Chessboard inner corners ``(N, 2)`` px of a grey image, and the method that found them."""
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, corners = cv2.findChessboardCorners(gray, pattern, flags=flags)
    if ok:
        corners = cv2.cornerSubPix(gray, corners.astype(np.float32), (5, 5), (-1, -1), _SUBPIX)
        return corners.reshape(-1, 2).astype(np.float64), "classic"
    ok, corners = cv2.findChessboardCornersSB(gray, pattern, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
    if ok:
        return corners.reshape(-1, 2).astype(np.float64), "sb"
    return None, ""


def _square_mean(gray: np.ndarray, quad: np.ndarray) -> float:
    """Mean intensity inside a quadrilateral ``(4, 2)`` px (shrunk to its middle half)."""
    c = quad.mean(axis=0)
    inner = (c + 0.5 * (quad - c)).astype(np.int32)
    mask = np.zeros(gray.shape, np.uint8)
    cv2.fillConvexPoly(mask, inner, 1)
    return float(cv2.mean(gray, mask)[0])


def canonical_orientation(gray: np.ndarray, corners: np.ndarray, pattern: tuple[int, int]) -> tuple[np.ndarray, bool]:
    """Put detected corners in the board's own order, so every view numbers them alike.

    A detector can report the corners starting from either end of the board (a 180-degree turn).
    When ``cols + rows`` is odd the two readings differ in colour: the square between the first
    2x2 corners is dark in one and light in the other. We keep the reading where it is dark.

    Returns the corners and whether they were reversed. Boards with ``cols + rows`` even are
    180-degree symmetric; their order is left as detected (and resolved across views by
    :func:`consistent_flips`).
    """
    cols, rows = pattern
    if (cols + rows) % 2 == 0:
        return corners, False
    grid = corners.reshape(rows, cols, 2)
    first = np.array([grid[0, 0], grid[0, 1], grid[1, 1], grid[1, 0]])
    second = np.array([grid[0, 1], grid[0, 2], grid[1, 2], grid[1, 1]])
    if _square_mean(gray, first) > _square_mean(gray, second):
        return corners[::-1].copy(), True
    return corners, False


def board_sharpness(gray: np.ndarray, corners: np.ndarray) -> float:
    """Variance of the Laplacian inside the board's convex hull (higher is sharper)."""
    hull = cv2.convexHull(corners.astype(np.float32)).astype(np.int32)
    mask = np.zeros(gray.shape, np.uint8)
    cv2.fillConvexPoly(mask, hull, 1)
    lap = cv2.Laplacian(gray, cv2.CV_64F)
    values = lap[mask.astype(bool)]
    return float(values.var()) if values.size else 0.0


def find_images(folder: Path) -> dict[str, list[Path]]:
    """Per camera subfolder, its image files (sorted); raises if there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(folder, "calibration image folder not found")
    cams = {}
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        files = sorted(p for p in sub.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if files:
            cams[sub.name] = files
    if not cams:
        raise CalibrationError(folder, "no camera subfolders with images (expected DIR/<camera>/*.png or *.jpg)")
    return cams


def detect_all(
    images: dict[str, list[Path]], settings: CalibSettings, progress: Callable[[int, int], None] | None = None
) -> tuple[dict[str, list[Detection]], dict[str, tuple[int, int]]]:
    """Detect and orient corners in every image; returns detections and each camera's image size."""
    total = sum(len(v) for v in images.values())
    done = 0
    out: dict[str, list[Detection]] = {}
    sizes: dict[str, tuple[int, int]] = {}
    for cam, files in images.items():
        dets = []
        for path in files:
            gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if gray is None:
                raise CalibrationError(path, "cannot be read as an image")
            size = (gray.shape[1], gray.shape[0])
            if sizes.setdefault(cam, size) != size:
                raise CalibrationError(path, f"image size {size[0]}x{size[1]} differs from the camera's other images ({sizes[cam][0]}x{sizes[cam][1]})")
            det = Detection(cam, path, path.stem)
            corners, method = detect_corners(gray, settings.pattern)
            if corners is None:
                det.rejected = "no board found"
            else:
                det.corners, det.flipped = canonical_orientation(gray, corners, settings.pattern)
                det.method = method
                det.sharpness = board_sharpness(gray, det.corners)
            dets.append(det)
            done += 1
            if progress is not None:
                progress(done, total)
        out[cam] = dets
    if not any(d.corners is not None for dets in out.values() for d in dets):
        cols, rows = settings.pattern
        raise CalibrationError(None, f"no {cols}x{rows} chessboard found in any of {total} images (is --pattern right? it counts inner corners)")
    return out, sizes


def reject_blurred(dets: Sequence[Detection], ratio: float, min_keep: int) -> None:
    """Mark detections whose board is much blurrier than the camera's median (never below ``min_keep``)."""
    found = [d for d in dets if d.usable]
    if not found:
        return
    median = float(np.median([d.sharpness for d in found]))
    threshold = ratio * median
    for d in sorted(found, key=lambda d: d.sharpness):
        if d.sharpness >= threshold or sum(x.usable for x in dets) <= min_keep:
            break
        d.rejected = f"blurred (Laplacian variance {d.sharpness:.0f} < {threshold:.0f} = {ratio:g} x camera median)"


# --- intrinsics -------------------------------------------------------------------------------


@dataclass
class IntrinsicsResult:
    """One camera's intrinsic calibration."""

    camera: str
    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    per_image_rms: dict[str, float]
    coverage: float
    warnings: list[str] = field(default_factory=list)


def _flags(model: str) -> int:
    return cv2.CALIB_RATIONAL_MODEL if model == "rational" else 0


def _per_image_rms(obj: np.ndarray, img: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, K: np.ndarray, dist: np.ndarray) -> float:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))


def coverage(corner_sets: Sequence[np.ndarray], image_size: tuple[int, int]) -> float:
    """Share of the image area covered by the union of the boards' convex hulls."""
    w, h = image_size
    s = 200.0 / max(w, h)
    mask = np.zeros((max(1, int(h * s)), max(1, int(w * s))), np.uint8)
    for c in corner_sets:
        cv2.fillConvexPoly(mask, cv2.convexHull((c * s).astype(np.float32)).astype(np.int32), 1)
    return float(mask.mean())


def calibrate_intrinsics(dets: Sequence[Detection], image_size: tuple[int, int], settings: CalibSettings, initial: Camera | None = None) -> IntrinsicsResult:
    """Calibrate one camera from its usable detections, dropping reprojection outliers one by one.

    An image is dropped while the worst per-image RMS exceeds ``max(outlier_px, 3 x median)``
    and more than ``min_images`` remain.
    """
    cam = dets[0].camera
    obj = settings.object_points()
    flags = _flags(settings.model)
    K0 = dist0 = None
    if initial is not None:
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
        K0, dist0 = initial.K.copy(), np.zeros(8 if settings.model == "rational" else 5)
        dist0[: min(len(initial.dist), len(dist0))] = initial.dist[: len(dist0)]
    while True:
        use = [d for d in dets if d.usable]
        if len(use) < settings.min_images:
            raise CalibrationError(None, f"camera {cam!r}: only {len(use)} usable images (at least {settings.min_images} needed); see the rejections above")
        imgs = [d.corners.astype(np.float32) for d in use]
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
            [obj] * len(use),
            imgs,
            image_size,
            None if K0 is None else K0.copy(),
            None if dist0 is None else dist0.copy(),
            flags=flags,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10),
        )
        errs = {d.path.name: _per_image_rms(obj, d.corners, r, t, K, dist) for d, r, t in zip(use, rvecs, tvecs)}
        worst = max(use, key=lambda d: errs[d.path.name])
        limit = max(settings.outlier_px, 3 * float(np.median(list(errs.values()))))
        if errs[worst.path.name] > limit and len(use) > settings.min_images:
            worst.rejected = f"reprojection outlier ({errs[worst.path.name]:.2f} px > {limit:.2f} px)"
            continue
        break
    result = IntrinsicsResult(cam, image_size, K, dist.ravel(), float(rms), errs, coverage(imgs, image_size))
    if rms > 1.0:
        result.warnings.append(f"RMS {rms:.2f} px > 1 px")
    if len(use) < 10:
        result.warnings.append(f"only {len(use)} images used (< 10)")
    if result.coverage < 0.3:
        result.warnings.append(f"boards cover only {100 * result.coverage:.0f}% of the image: distortion far from them is extrapolated")
    return result


# --- extrinsics -------------------------------------------------------------------------------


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


def _cam(intr: IntrinsicsResult, R: np.ndarray, t: np.ndarray, kind: str) -> Camera:
    return Camera(intr.camera, kind, intr.image_size[0], intr.image_size[1], intr.K, intr.dist, R, t)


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


# --- quality ----------------------------------------------------------------------------------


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


# --- the whole run ----------------------------------------------------------------------------


@dataclass
class CalibrationResult:
    """A calibrated rig (``None`` for an intrinsics-only run) and its report.

    ``cameras`` holds every calibrated camera; for an intrinsics-only run their poses are
    placeholders and only the intrinsics are meaningful (see :func:`intrinsics_to_dict`).
    """

    rig: Rig | None
    report: dict[str, Any]
    detections: dict[str, list[Detection]]
    cameras: tuple[Camera, ...] = ()


def session_to_capture_dir(session_path: Path, out: Path, max_captures: int = 60) -> Path:
    """Lay out a SESSION recorded in calibration mode as DIR/<camera>/NNNNNN.png captures.

    Frame sets come from the sync step's matching (nearest host timestamp); up to
    ``max_captures`` complete sets, evenly spaced over the session, are written as PNG.
    """
    from analysis.pipeline.sync import match_frame_sets
    from recorder.session import open_session

    session = open_session(session_path)
    colour = [n for n, info in session.streams.items() if info.spec.kind == "colour"]
    sets = match_frame_sets({n: session.timestamps(n).host_time_ns for n in colour}, {n: session.streams[n].spec.fps for n in colour})
    complete = np.flatnonzero(sets.complete)
    if complete.size == 0:
        raise CalibrationError(session_path, "no frame set holds a frame of every colour stream")
    chosen = complete[np.unique(np.linspace(0, complete.size - 1, min(max_captures, complete.size)).round().astype(int))]
    for name in colour:
        folder = out / session.streams[name].spec.camera
        folder.mkdir(parents=True, exist_ok=True)
        wanted = {int(sets.frame_index[name][k]): k for k in chosen}
        for i, frame in enumerate(session.frames(name, 0, max(wanted) + 1)):
            if i in wanted:
                cv2.imwrite(str(folder / f"{wanted[i]:06d}.png"), frame)
    return out


def calibrate_rig(
    folder: str | Path,
    settings: CalibSettings,
    initial: Rig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> CalibrationResult:
    """Calibrate every camera found in ``folder`` (see the module docstring); ``folder`` may also be
    a SESSION recorded in calibration mode (its frame sets are the synchronised captures)."""
    folder = Path(folder)
    if (folder / "session.json").is_file():
        import tempfile

        with tempfile.TemporaryDirectory(prefix="asmcheck-calib-") as tmp:
            result = calibrate_rig(session_to_capture_dir(folder, Path(tmp)), settings, initial, progress)
        result.rig = None if result.rig is None else Rig(result.rig.cameras, result.rig.world_camera, source=f"asmcheck calibrate {folder.name} (session)")
        return result
    images = find_images(Path(folder))
    world = settings.world or next(iter(images))
    if world not in images:
        raise CalibrationError(folder, f"--world {world!r}: no such camera folder (cameras: {', '.join(images)})")
    order = [world, *(c for c in images if c != world)]
    images = {c: images[c] for c in order}
    dets, sizes = detect_all(images, settings, progress)
    intr: dict[str, IntrinsicsResult] = {}
    for cam, ds in dets.items():
        reject_blurred(ds, settings.blur_ratio, settings.min_images)
        guess = initial[cam] if initial is not None and cam in initial.names else None
        intr[cam] = calibrate_intrinsics(ds, sizes[cam], settings, guess)
    kinds = {c: ("rgbd" if c in settings.rgbd else "rgb") for c in order}
    report: dict[str, Any] = {
        "pattern": list(settings.pattern),
        "square_mm": settings.square_mm,
        "model": settings.model,
        "world_camera": world,
        "cameras": {},
        "warnings": [],
    }
    for cam, r in intr.items():
        ds = dets[cam]
        report["cameras"][cam] = {
            "image_size": list(r.image_size),
            "fx": float(r.K[0, 0]),
            "fy": float(r.K[1, 1]),
            "cx": float(r.K[0, 2]),
            "cy": float(r.K[1, 2]),
            "dist": r.dist.tolist(),
            "rms_px": r.rms_px,
            "images": len(ds),
            "used": sum(d.usable for d in ds),
            "coverage": r.coverage,
            "flipped_detections": sum(d.flipped for d in ds),
            "sb_detections": sum(d.method == "sb" for d in ds),
            "rejected": [{"file": d.path.name, "reason": d.rejected} for d in ds if d.rejected],
            "per_image_rms_px": r.per_image_rms,
        }
        report["warnings"] += [f"{cam}: {w}" for w in r.warnings]
    if settings.intrinsics_only or len(intr) == 1:
        report["extrinsics"] = None
        cams = tuple(_cam(intr[c], np.eye(3), np.zeros(3), kinds[c]) for c in order)
        return CalibrationResult(None, report, dets, cams)
    ext = calibrate_extrinsics(dets, intr, world, settings)
    cams = tuple(_cam(intr[c], ext.R[c], ext.t[c], kinds[c]) for c in order)
    rig = Rig(cams, world, source=f"asmcheck calibrate {Path(folder).name}")
    report["extrinsics"] = {
        c: {
            "stereo_rms_px": ext.stereo_rms_px.get(c),
            "joint_rms_px": ext.ba_rms_px[c],
            "captures": ext.captures_used[c],
            "center_world_m": (-ext.R[c].T @ ext.t[c]).tolist(),
        }
        for c in order
    }
    report["board"] = board_quality(rig, dets, settings)
    report["warnings"] += ext.warnings
    return CalibrationResult(rig, report, dets, cams)


INTRINSICS_KIND = "asmcheck intrinsics"


def intrinsics_to_dict(cameras: Sequence[Camera]) -> dict[str, Any]:
    """JSON of intrinsics only (what ``--intrinsics-only`` writes; not a rig: it has no poses)."""
    return {
        "schema_version": 1,
        "kind": INTRINSICS_KIND,
        "cameras": [{"name": c.name, "kind": c.kind, "image_size": [c.width, c.height], "K": c.K.tolist(), "dist": c.dist.tolist()} for c in cameras],
    }


def load_initial_intrinsics(path: str | Path) -> Rig:
    """Starting intrinsics from a rig file or an intrinsics-only file (poses are ignored)."""
    import json

    from recorder.rig import load_rig

    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(path, "initial intrinsics file not found") from None
    except json.JSONDecodeError as exc:
        raise CalibrationError(path, f"not valid JSON ({exc.msg})") from None
    if isinstance(data, dict) and data.get("kind") == INTRINSICS_KIND:
        try:
            cams = tuple(
                Camera(c["name"], c["kind"], c["image_size"][0], c["image_size"][1], c["K"], c["dist"], np.eye(3), np.zeros(3)) for c in data["cameras"]
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(path, f"malformed intrinsics file ({exc})") from None
        return Rig(cams, cams[0].name, source=str(path))  # a container of intrinsics; the poses are not used
    return load_rig(path)


def report_lines(report: dict[str, Any]) -> list[str]:
    """The report as a terminal table."""
    cols, rows = report["pattern"]
    lines = [f"pattern {cols}x{rows}, square {report['square_mm']:g} mm, model {report['model']}, world = {report['world_camera']}"]
    lines.append(f"  {'camera':<8}{'size':>11}{'fx':>9}{'fy':>9}{'cx':>8}{'cy':>8}{'RMS px':>8}{'used':>7}{'cover':>7}{'stereo':>8}{'joint':>7}")
    ext = report.get("extrinsics") or {}
    for cam, c in report["cameras"].items():
        e = ext.get(cam, {})
        stereo = e.get("stereo_rms_px")
        joint = e.get("joint_rms_px")
        stereo_txt = "" if stereo is None else f"{stereo:.3f}"
        joint_txt = "" if joint is None else f"{joint:.3f}"
        size = f"{c['image_size'][0]}x{c['image_size'][1]}"
        lines.append(
            f"  {cam:<8}{size:>11}{c['fx']:>9.2f}{c['fy']:>9.2f}{c['cx']:>8.1f}{c['cy']:>8.1f}{c['rms_px']:>8.3f}"
            f"{c['used']:>4}/{c['images']:<2}{100 * c['coverage']:>6.0f}%{stereo_txt:>8}{joint_txt:>7}"
        )
    flipped = {cam: c["flipped_detections"] for cam, c in report["cameras"].items() if c["flipped_detections"]}
    if flipped:
        lines.append("  detections found from the board's other end and re-ordered: " + ", ".join(f"{c} {n}" for c, n in flipped.items()))
    for cam, c in report["cameras"].items():
        for r in c["rejected"]:
            lines.append(f"  rejected {cam}/{r['file']}: {r['reason']}")
    board = report.get("board")
    if board and board.get("captures"):
        lines.append(
            f"  board from {board['captures']} synchronised captures: edge {board['edge_mean_mm']:.2f} mm (error {board['edge_mean_error_mm']:.2f} mm), "
            f"triangulated corners reproject at {board['triangulation_reprojection_rms_px']:.2f} px RMS"
        )
    lines += [f"  WARNING {w}" for w in report["warnings"]]
    return lines
