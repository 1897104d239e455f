"""The chessboard and what is found of it: settings, corner detection in one canonical order, sharpness, curation of blurred views."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from recorder.errors import CalibrationError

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


__all__ = ["CalibSettings", "Detection", "board_sharpness", "canonical_orientation", "detect_all", "detect_corners", "reject_blurred"]
