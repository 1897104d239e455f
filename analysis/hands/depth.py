"""Depth step: the Kinect's registered depth at each Kinect 2D keypoint.

For each keypoint the median of the valid pixels (non-zero, inside the sensor's range) in a
``(2r+1) x (2r+1)`` neighbourhood; invalid or out of range becomes NaN. Depth sees the skin, not
the joint centre: the fusion step adds ``settings.depth.surface_offset_mm``. A depth frame of a damaged
segment gives NaN (noted for the report). Output ``analysis/depth.npz``: ``depth_mm (T, H, 21)``.
"""

from __future__ import annotations

import numpy as np

from analysis.hands import keypoints2d
from analysis.pipeline.context import StepContext
from analysis.pipeline.sync import OUTPUT as SYNC_OUTPUT
from analysis.pipeline.sync import read_frame_sets
from recorder.arrays import check_shape

OUTPUT = "depth.npz"
RANGE_MM = (250.0, 5460.0)  # widest Azure Kinect range (WFOV binned); NFOV is 500-3860


def sample_depth(depth_mm: np.ndarray, px: np.ndarray, radius: int) -> np.ndarray:
    """Robust depth at pixel positions.

    Parameters
    ----------
    depth_mm
        ``(H, W)`` uint16 millimetres, 0 = invalid.
    px
        ``(J, 2)`` pixel coordinates (NaN allowed).
    radius
        Neighbourhood half size in pixels.

    Returns
    -------
    ``(J,)`` float millimetres; NaN where no valid pixel in range.
    """
    check_shape("px", px, ("J", 2))
    h, w = depth_mm.shape
    out = np.full(px.shape[0], np.nan)
    ok = np.all(np.isfinite(px), axis=1)
    if not ok.any():
        return out
    c = np.rint(px[ok]).astype(int)
    offs = np.arange(-radius, radius + 1)
    ys = np.clip(c[:, 1, None, None] + offs[None, :, None], 0, h - 1)
    xs = np.clip(c[:, 0, None, None] + offs[None, None, :], 0, w - 1)
    inside = (c[:, 0] >= 0) & (c[:, 0] < w) & (c[:, 1] >= 0) & (c[:, 1] < h)
    patch = depth_mm[ys, xs].reshape(len(c), -1).astype(float)
    patch[(patch < RANGE_MM[0]) | (patch > RANGE_MM[1])] = np.nan
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(patch, axis=1)
    med[~inside] = np.nan
    out[ok] = med
    return out


def run(ctx: StepContext) -> list[str]:
    """The pipeline step (see the module docstring)."""
    session = ctx.session
    kp = keypoints2d.load(ctx.analysis_dir / keypoints2d.OUTPUT)
    sets = read_frame_sets(ctx.analysis_dir / SYNC_OUTPUT)
    world = str(kp["views"][0])
    depth_streams = [n for n, i in session.streams.items() if i.spec.kind == "depth" and i.spec.camera == world]
    T, H = kp["px"].shape[1:3]
    depth = np.full((T, H, 21), np.nan)
    if not depth_streams:
        ctx.save_npz(OUTPUT, depth_mm=depth)
        return [f"no depth stream for {world!r}: fusion uses the views only"]
    name = depth_streams[0]
    idx = sets.frame_index[name]
    want = {int(f): t for t, f in enumerate(idx.filled(-1)) if f >= 0 and kp["present"][0, t].any()}
    radius = ctx.procedure.settings.depth.radius_px
    last = max(want) if want else -1
    for i, frame in session.readable_frames(name, 0, last + 1, ctx.note_damage):
        t = want.get(i)
        if t is not None:
            depth[t] = sample_depth(frame, kp["px"][0, t].reshape(-1, 2), radius).reshape(H, 21)
        if i % 50 == 0:
            ctx.progress(i + 1, last + 1)
    ctx.save_npz(OUTPUT, depth_mm=depth)
    valid = np.isfinite(depth)
    seen = kp["present"][0]  # (T, H)
    share = valid[seen].mean() if seen.any() else float("nan")
    return [f"depth from {name!r}: valid at {100 * share:.1f}% of the Kinect keypoints it saw ({int(valid.sum())} of {int(seen.sum()) * 21})"]
