"""Standard templates: a correct session's actions, registered for its procedure (``asmcheck template add``).

A template folder ``<templates dir>/<procedure slug>/`` holds ``template.json`` (the source
session, its action frame-set ranges and times) and ``actions.npz`` (each action's right-hand 3D
keypoints, ``(T, 21, 3)`` metres, world frame, key ``action_<id>``). The source session stays where
it is; the review reads its videos from there.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from analysis.hands.keypoints3d import OUTPUT as KEYPOINTS
from analysis.hands.keypoints3d import read_keypoints3d
from analysis.pipeline.context import read_output_arrays
from analysis.verdict import actions as actions_step
from recorder.config import Procedure
from recorder.errors import AsmcheckError
from recorder.file_reading import read_json_object

TEMPLATE = "template.json"
JOINTS = "actions.npz"


def slug(name: str) -> str:
    """A folder name for a procedure name."""
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-") or "procedure"


def template_dir(procedure: Procedure, root: Path | None = None) -> Path:
    """Where the templates of ``procedure`` live: ``root`` (or ``procedure.templates.dir``, relative
    to the working directory) / its slug."""
    return Path(procedure.templates.dir if root is None else root) / slug(procedure.name)


@dataclass
class Template:
    """A registered template."""

    folder: Path
    session: Path
    actions: dict[int, dict]  # action id -> {"start_set", "end_set", "start_ns", "end_ns", "name"}
    joints: dict[int, np.ndarray]  # action id -> (T, 21, 3) metres


def add_template(session_path: Path, procedure: Procedure, root: Path | None = None, force: bool = False) -> Template:
    """Register an analysed, correct session's actions as its procedure's template.

    Refused when an action is missing, repeated or flagged (a template must be a correct
    assembly), when an action's hand was fused in fewer than ``settings.score.min_hand_share`` of
    its frame sets (a template with little hand data makes every later score meaningless), and
    when a template exists (unless ``force``).
    """
    session_path = Path(session_path).resolve()
    a = session_path / "analysis"
    path = a / actions_step.OUTPUT
    acts = actions_step.read_actions(session_path)
    ids = [act["action"] for act in acts.get("actions", [])]
    expected = [act.id for act in procedure.actions]
    if ids != expected or acts.get("flags"):
        problems = "; ".join(acts.get("flags", [])) or f"actions {ids}, expected {expected}"
        raise AsmcheckError(path, f"not a correct assembly, cannot be a template ({problems})")
    X = read_keypoints3d(a / KEYPOINTS)["X"]
    need = procedure.settings.score.min_hand_share
    for act in acts["actions"]:
        seg = X[act["start_set"] : act["end_set"] + 1]
        share = float(np.all(np.isfinite(seg), axis=(1, 2)).mean()) if len(seg) else 0.0
        if share < need:
            problem = f"action {act['action']} ({act['name']}): the hand was fused in {share:.0%} of its frame sets (a template needs {need:.0%})"
            raise AsmcheckError(a / KEYPOINTS, f"{problem}; choose another session")
    folder = template_dir(procedure, root)
    if (folder / TEMPLATE).exists() and not force:
        raise AsmcheckError(folder, "a template for this procedure exists; pass --force to replace it (nothing was overwritten)")
    folder.mkdir(parents=True, exist_ok=True)
    joints = {act["action"]: X[act["start_set"] : act["end_set"] + 1] for act in acts["actions"]}
    meta = {
        "procedure": procedure.name,
        "session": str(session_path),
        "actions": [{k: act[k] for k in ("action", "name", "start_set", "end_set", "start_ns", "end_ns")} for act in acts["actions"]],
    }
    tmp = folder / f".{JOINTS}.incomplete"
    with tmp.open("wb") as fh:
        np.savez(fh, **{f"action_{k}": v for k, v in joints.items()})
    tmp.replace(folder / JOINTS)
    (folder / TEMPLATE).write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return load_template(procedure, root)


def load_template(procedure: Procedure, root: Path | None = None) -> Template | None:
    """The procedure's template, or ``None`` where none is registered."""
    folder = template_dir(procedure, root)
    path = folder / TEMPLATE
    if not path.exists():
        return None
    meta = read_json_object(path, AsmcheckError)
    try:
        actions = {int(act["action"]): act for act in meta["actions"]}
        session = Path(meta["session"])
    except (KeyError, TypeError, ValueError) as exc:
        raise AsmcheckError(path, f"not a template written by asmcheck ({type(exc).__name__}: {exc})") from None
    data = read_output_arrays(folder / JOINTS, [f"action_{k}" for k in actions], "register the template again (`asmcheck template add`)")
    return Template(folder, session, actions, {k: data[f"action_{k}"] for k in actions})
