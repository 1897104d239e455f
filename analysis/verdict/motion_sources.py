"""The similarity model's motions by ``--data`` spec: FPHA files, the simulator's motion model, or the
actions of analysed sessions.

An analysed session's actions are cut from its fused keypoints at the actions step's boundaries
(:mod:`analysis.verdict.actions`), so reading them sits above both the hands and the similarity
sub-packages; FPHA and simulated motions come from :mod:`analysis.similarity.motion_data`.
"""

from __future__ import annotations

import logging
from pathlib import Path

from analysis.hands.keypoints3d import OUTPUT, read_keypoints3d
from analysis.similarity.motion_data import WRONG_MOTION, Motion, fused_count, fused_span, load_fpha, scorable, simulated_motions, unfused_joints
from analysis.verdict import actions as actions_step
from recorder.errors import AsmcheckError
from recorder.sim.truth import wrong_motion_actions

logger = logging.getLogger(__name__)


def parse_data_spec(spec: str) -> tuple[str, str]:
    """``fpha:DIR``, ``sessions:DIR`` or ``sim:N`` -> (kind, the folder or the count)."""
    kind, sep, value = spec.partition(":")
    if not sep or kind not in ("fpha", "sessions", "sim") or not value:
        raise AsmcheckError(None, f"--data {spec!r}: expected fpha:DIR, sessions:DIR or sim:N")
    if kind == "sim" and not (value.isdigit() and int(value) >= 2):
        raise AsmcheckError(None, f"--data {spec!r}: sim:N takes a number of simulated sessions, at least 2")
    return kind, value


def load_data(spec: str) -> list[Motion]:
    """The motions of one ``--data`` spec (see :func:`parse_data_spec`)."""
    kind, value = parse_data_spec(spec)
    if kind == "fpha":
        return load_fpha(Path(value))
    if kind == "sessions":
        return load_sessions(Path(value))
    return simulated_motions(int(value))


def session_actions(session_path: Path) -> list[Motion]:
    """The actions of an analysed session (``analysis/keypoints3d.parquet`` + ``analysis/actions.json``), right hand."""
    session_path = Path(session_path)
    acts = actions_step.read_actions(session_path)
    X = read_keypoints3d(session_path / "analysis" / OUTPUT)["X"]
    return [
        Motion(X[act["start_set"] : act["end_set"] + 1], str(act["action"]), session_path.name, f"{session_path}#action{act['action']}")
        for act in acts.get("actions", [])
        if act["end_set"] > act["start_set"]
    ]


def load_sessions(root: Path, min_frames: int = 5) -> list[Motion]:
    """Actions of every analysed SESSION under ``root`` (``root`` itself or its subfolders), for training.

    The label is the action id; an action the simulator's truth marks as done with the wrong motion
    is labelled ``<id>-wrong-motion``, a different class, so that it pairs as *different* with the
    correct executions. Each action runs from its first to its last frame with a fused hand
    (:func:`~analysis.similarity.motion_data.fused_span`); actions with fewer than ``min_frames`` fused frames are skipped.
    """
    root = Path(root)
    folders = [root] if (root / "analysis" / "actions.json").exists() else sorted(p for p in root.iterdir() if (p / "analysis" / "actions.json").exists())
    if not folders:
        raise AsmcheckError(root, "no analysed sessions here (SESSION/analysis/actions.json)")
    out = []
    for folder in folders:
        wrong = {str(a) for a in wrong_motion_actions(folder)}
        for m in session_actions(folder):
            joints = fused_span(m.joints)
            if not scorable(joints, min_frames):
                never = unfused_joints(joints).tolist()
                logger.warning("%s: action %s has %d frames with the hand (joints never fused: %s), skipped", folder, m.action, fused_count(joints), never)
                continue
            label = f"{m.action}{WRONG_MOTION}" if m.action in wrong else m.action
            out.append(Motion(joints, label, m.subject, m.source))
    return out
