"""How far the fused right hand's shape is from the simulator's truth, per action: what `SimulatedNoise` imitates.

    .venv/bin/python tools/fused_hand_error.py SESSION ...      (analysed simulated sessions)
    .venv/bin/python tools/fused_hand_error.py --sim 30         (SimulatedNoise on the simulator's motion model)
    .venv/bin/python tools/fused_hand_error.py --per-action SESSION ...   (one line per action, with its similarity)

For every action of each SESSION (``analysis/actions.json``) with at least 5 frame sets with the hand,
the fused joints relative to the wrist against the true ones (``ground_truth/kinect.joints3d.npy``),
millimetres, split into the part constant over the action (its mean) and the rest (per frame); the wrist's
own error; and the lag-1 correlation of the per-frame part. ``--per-action`` prints each action's errors with the
similarity the score step gave it (``analysis/scores.json``) instead of the percentiles. ``--sim N``: the same for the actions of N
simulated sessions (:func:`analysis.similarity.motion_data.simulated_motions`), their noisy joints against
their clean ones. Prints the 10th / 50th / 90th percentile over the actions of each RMS per axis.
Reports, sets no target.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from analysis.hands.keypoints3d import OUTPUT as KEYPOINTS
from analysis.hands.keypoints3d import read_keypoints3d
from analysis.similarity.motion_data import hand_frames
from analysis.verdict.actions import read_actions
from analysis.verdict.score import OUTPUT as SCORES
from analysis.verdict.score import read_scores
from recorder.errors import AsmcheckError

TIPS, KNUCKLES = [4, 8, 12, 16, 20], [5, 9, 13, 17]


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.nanmean(x**2)))


def action_errors(fused: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """``(T, 21, 3)`` fused (NaN where not fused) and true joints (metres, world frame) of one action's frame sets with
    the hand -> RMS per axis, mm."""
    e = ((fused - fused[:, :1]) - (true - true[:, :1])) * 1000
    constant = np.nanmean(e, axis=0)
    per_frame = e - constant
    a, b = per_frame[:-1, 1:].reshape(-1), per_frame[1:, 1:].reshape(-1)
    a, b = a[np.isfinite(a) & np.isfinite(b)], b[np.isfinite(a) & np.isfinite(b)]
    return {
        "wrist": rms((fused[:, 0] - true[:, 0]) * 1000),
        "constant": rms(constant[1:]),
        "per frame": rms(per_frame[:, 1:]),
        "tips, constant": rms(constant[TIPS]),
        "knuckles, constant": rms(constant[KNUCKLES]),
        "lag-1 correlation": float(np.sum(a * b) / np.sqrt(np.sum(a * a) * np.sum(b * b))),
    }


def session_errors(session: Path) -> list[dict]:
    """Each action's errors (:func:`action_errors`) with ``session``, ``action`` and, where scored, ``similarity``."""
    truth = session / "ground_truth" / "kinect.joints3d.npy"
    if not truth.is_file():
        raise AsmcheckError(truth, "missing: not a simulated session")
    acts = read_actions(session)
    has_scores = (session / "analysis" / SCORES).is_file()
    scored = {a["action"]: a["similarity"] for a in read_scores(session)["actions"]} if has_scores else {}
    X = read_keypoints3d(session / "analysis" / KEYPOINTS)["X"]
    J = np.load(truth)[: len(X)]
    out = []
    for act in acts.get("actions", []):
        x, j = X[act["start_set"] : act["end_set"] + 1], J[act["start_set"] : act["end_set"] + 1]
        x, j = x[: len(j)], j[: len(x)]
        keep = hand_frames(x) & np.isfinite(x[:, 0, 0])
        if keep.sum() >= 5:
            out.append({"session": session.name, "action": act["action"], **action_errors(x[keep], j[keep]), "similarity": scored.get(act["action"])})
    return out


def simulated_errors(n: int) -> list[dict[str, float]]:
    from analysis.similarity.motion_data import simulated_motions

    out = []
    for m in simulated_motions(n, seed=5):
        keep = hand_frames(m.joints)
        out.append(action_errors(m.joints[keep], m.clean[keep]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="*", type=Path)
    ap.add_argument("--sim", type=int, help="N simulated sessions instead of analysed ones")
    ap.add_argument("--per-action", action="store_true", help="one line per action of the SESSIONs, with its similarity")
    args = ap.parse_args()
    if bool(args.sessions) == (args.sim is not None):
        ap.error("give analysed SESSIONs or --sim N")
    try:
        rows = simulated_errors(args.sim) if args.sim is not None else [r for s in args.sessions for r in session_errors(s)]
    except AsmcheckError as exc:
        ap.exit(2, f"error: {exc}\n")
    if not rows:
        ap.exit(2, "error: no action with 5 or more frame sets with the hand\n")
    keys = [k for k in rows[0] if k not in ("session", "action", "similarity")]
    if args.per_action:
        print("session action similarity " + " / ".join(keys) + " (mm; lag-1: a correlation)")
        for r in rows:
            sim = "-" if r.get("similarity") is None else f"{r['similarity']:.3f}"
            print(f"{r.get('session', '-')} {r.get('action', '-')} {sim} " + " ".join(f"{r[k]:.2f}" for k in keys))
        return
    print(f"{len(rows)} actions; RMS per axis in mm (lag-1: a correlation), 10th / 50th / 90th percentile")
    for key in keys:
        p = np.percentile([r[key] for r in rows], [10, 50, 90])
        print(f"  {key:20s} {p[0]:6.2f} {p[1]:6.2f} {p[2]:6.2f}")


if __name__ == "__main__":
    main()
