"""Convert one DexYCB sequence's labels into an asmcheck rig JSON and a 3D truth array.

    .venv/bin/python tools/dex_ycb_to_asmcheck.py SEQ_DIR --out OUT_DIR [--cameras SERIAL ...] [--session SESSION]

SEQ_DIR holds ``meta.yml`` and one folder per camera serial with ``color_NNNNNN.jpg``,
``aligned_depth_to_color_NNNNNN.png`` and ``labels_NNNNNN.npz`` (``joint_3d`` 1x21x3 metres in that
camera's frame, ``joint_2d`` 1x21x2 pixels, -1 where unlabelled). The chosen cameras (default: all,
in ``meta.yml`` order) become the rig, the first one the world camera and the one with depth
(``rgbd``): intrinsics by a linear fit of its labels, poses by a rigid fit of the joints every camera
shares with the first (:mod:`analysis.hands.label_rig`); the residuals are printed. Writes
``OUT_DIR/rig.json`` and ``OUT_DIR/truth.npy``: ``(T, 21, 3)`` metres in the world frame, NaN where
unlabelled, row ``i`` = frame ``i`` of the world camera. Prints the ``asmcheck import`` and
``asmcheck eval keypoints`` commands. With ``--session`` (a SESSION already imported from these
cameras, run again after the import) it also writes the truth into ``SESSION/ground_truth/`` in the
simulator's format (``truth.json`` naming the world camera's stream as the reference, and that
stream's ``time_ns`` and ``joints3d`` arrays), so that the review shows the true hand. DexYCB is
licensed for non-commercial research only: keep OUT_DIR and SESSION outside the repository.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from analysis.hands.label_rig import fit_label_rig
from recorder.rig import save_rig
from recorder.session import open_session
from recorder.sim.truth import array_path, truth_dir, truth_path

SIZE = (640, 480)  # DexYCB's colour images (Intel RealSense D415)


def read_labels(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(T, 21, 3)`` metres and ``(T, 21, 2)`` px of one camera folder, NaN where unlabelled (DexYCB writes -1)."""
    files = sorted(folder.glob("labels_*.npz"))
    if not files:
        sys.exit(f"{folder}: no labels_*.npz files")
    j3, j2 = [], []
    for f in files:
        with np.load(f, allow_pickle=False) as d:
            a, b = d["joint_3d"][0].astype(float), d["joint_2d"][0].astype(float)
        missing = np.all(a == -1, axis=1)
        a[missing], b[missing] = np.nan, np.nan
        j3.append(a)
        j2.append(b)
    return np.stack(j3), np.stack(j2)


def serials(seq: Path) -> list[str]:
    """Camera serials in ``meta.yml`` order."""
    meta = (seq / "meta.yml").read_text(encoding="utf-8")
    block = meta.split("serials:", 1)[1].split("\n")
    out = []
    for line in block[1:]:
        m = re.match(r"\s*-\s*'?(\d+)'?\s*$", line)
        if not m:
            break
        out.append(m.group(1))
    return out


def write_session_truth(session_path: Path, stream: str, truth: np.ndarray) -> None:
    """``SESSION/ground_truth/``: ``truth`` ``(T, 21, 3)`` world metres, row ``i`` = frame ``i`` of ``stream``
    (the world camera's), as that stream's ``joints3d`` with its frames' host times (``time_ns``)."""
    session = open_session(session_path)
    if stream not in session.streams:
        sys.exit(f"{session_path}: no stream {stream!r} (import the world camera's images first)")
    host = session.timestamps(stream).host_time_ns
    if len(host) < len(truth):
        sys.exit(f"{session_path}: stream {stream!r} has {len(host)} frames, the labels {len(truth)}")
    truth_dir(session_path).mkdir(exist_ok=True)
    np.save(array_path(session_path, stream, "time_ns"), np.asarray(host[: len(truth)], np.int64))
    np.save(array_path(session_path, stream, "joints3d"), truth)
    info = {"reference_stream": stream, "source": "DexYCB labels (joint_3d), in the world camera's frame", "files": f"{stream}.{{time_ns,joints3d}}.npy"}
    truth_path(session_path).write_text(json.dumps(info, indent=2, sort_keys=True) + "\n", encoding="utf-8")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("seq", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--cameras", nargs="+", help="camera serials, the world camera (with depth) first (default: all, meta.yml order)")
    parser.add_argument("--session", type=Path, help="an imported SESSION of these cameras: write its ground_truth/ (the review's true hand)")
    args = parser.parse_args()
    names = args.cameras or serials(args.seq)
    labels = [read_labels(args.seq / n) for n in names]
    j3 = np.stack([a for a, _ in labels])
    j2 = np.stack([b for _, b in labels])
    fit = fit_label_rig(names, j3, j2, SIZE, depth_camera=names[0])
    args.out.mkdir(parents=True, exist_ok=True)
    save_rig(fit.rig, args.out / "rig.json")
    # truth in the world frame: every camera's labels mapped by its fitted pose, averaged (they agree to the pose residual)
    world = np.stack([(j3[v] - cam.t) @ cam.R for v, cam in enumerate(fit.rig)])
    with np.errstate(invalid="ignore"):
        truth = np.nanmean(world, axis=0) if len(names) > 1 else world[0]
    np.save(args.out / "truth.npy", truth)
    if args.session is not None:
        write_session_truth(args.session, names[0], truth)
    labelled = int(np.any(np.isfinite(truth[..., 0]), axis=1).sum())
    print(f"{len(names)} cameras, {truth.shape[0]} frames, {labelled} labelled")
    centre = np.nanmean(truth.reshape(-1, 3), axis=0)
    for v, cam in enumerate(fit.rig):
        c = cam.center_world
        view = cam.R[2]
        print(
            f"  {cam.name}: fx {cam.K[0, 0]:.2f} fy {cam.K[1, 1]:.2f} cx {cam.K[0, 2]:.2f} cy {cam.K[1, 2]:.2f}; intrinsics residual"
            f" {fit.reproj_px[v]:.3f} px RMS, pose residual {fit.pose_mm[v]:.3f} mm RMS; centre {np.round(c, 3).tolist()} m,"
            f" {np.linalg.norm(c - centre):.2f} m from the hand, looking along {np.round(view, 2).tolist()}"
        )
    cams = " ".join(f"--images {args.seq / n}/'color_*.jpg'" for n in names)
    depth = f"{args.seq / names[0]}/'aligned_depth_to_color_*.png'"
    print("import:", f"asmcheck import SESSION {cams} --depth-images {depth} --calibration {args.out / 'rig.json'} --fps 30")
    print("eval:  ", f"asmcheck eval keypoints SESSION --truth {args.out / 'truth.npy'}")


if __name__ == "__main__":
    main()
