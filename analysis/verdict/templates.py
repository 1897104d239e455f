"""Standard templates: correct sessions' actions, registered for their procedure (``asmcheck template add S1 S2 ...``).

A template folder ``<templates dir>/<procedure slug>/`` holds ``template.json`` and ``actions.npz``.
``template.json`` lists the *repetitions* (k correct sessions, k >= 3 recommended: each action's
threshold comes from how the repetitions score against each other, :mod:`analysis.verdict.thresholds`):
each one's source session and its action frame-set ranges and times; and, once computed, the
thresholds (``thresholds``: the model they were computed with, the false-alarm rate, and per
action the threshold, its source and the leave-one-out similarities). ``actions.npz`` holds each
action's right-hand 3D keypoints, ``(T, 21, 3)`` metres, world frame, key ``rep<i>_action_<id>``.
A folder written from one session by earlier versions (``session``, ``actions``, keys
``action_<id>``) loads as a template of one repetition. The source sessions stay where they are;
the review shows the first repetition's videos.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from analysis.hands.keypoints3d import OUTPUT as KEYPOINTS
from analysis.hands.keypoints3d import read_keypoints3d
from analysis.pipeline.context import read_output_arrays
from analysis.similarity.motion_data import fused_span, scorable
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


@dataclass(frozen=True)
class Repetition:
    """One correct session's actions in a template."""

    session: Path
    actions: dict[int, dict]  # action id -> {"start_set", "end_set", "start_ns", "end_ns", "name"}
    joints: dict[int, np.ndarray]  # action id -> (T, 21, 3) metres


@dataclass(frozen=True)
class Template:
    """A registered template: its repetitions (the first is the one the review shows) and its stored thresholds."""

    folder: Path
    repetitions: tuple[Repetition, ...]
    thresholds: dict | None = None  # template.json's "thresholds", None until computed

    @property
    def session(self) -> Path:
        return self.repetitions[0].session

    @property
    def actions(self) -> dict[int, dict]:
        return self.repetitions[0].actions

    @property
    def joints(self) -> dict[int, np.ndarray]:
        return self.repetitions[0].joints

    def action_joints(self, action: int) -> list[np.ndarray]:
        """Every repetition's ``(T, 21, 3)`` hand of one action (repetitions without it left out)."""
        return [r.joints[action] for r in self.repetitions if action in r.joints]

    def scorable_joints(self, action: int) -> list[np.ndarray]:
        """:meth:`action_joints` of the repetitions with enough hand data to score (:func:`~analysis.similarity.motion_data.scorable`)."""
        return [j for j in self.action_joints(action) if scorable(fused_span(j))]


def _correct_actions(session_path: Path, procedure: Procedure) -> tuple[list[dict], np.ndarray]:
    """An analysed session's actions and keypoints, refused unless a correct assembly with enough hand data."""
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
    return acts["actions"], X


def add_template(sessions: Sequence[Path], procedure: Procedure, root: Path | None = None, force: bool = False) -> Template:
    """Register analysed, correct sessions' actions as their procedure's template, one repetition each.

    Refused when a session's action is missing, repeated or flagged (a template must be a correct
    assembly), when an action's hand was fused in fewer than ``settings.score.min_hand_share`` of
    its frame sets (a template with little hand data makes every later score meaningless), when a
    session is given twice, and when a template exists (unless ``force``). Every session is checked
    before anything is written.
    """
    paths = [Path(s).resolve() for s in sessions]
    if not paths:
        raise AsmcheckError(None, "no sessions to register")
    twice = sorted({str(p) for p in paths if paths.count(p) > 1})
    if twice:
        raise AsmcheckError(Path(twice[0]), "given twice: each repetition must be another session")
    checked = [(p, *_correct_actions(p, procedure)) for p in paths]
    folder = template_dir(procedure, root)
    if (folder / TEMPLATE).exists() and not force:
        raise AsmcheckError(folder, "a template for this procedure exists; pass --force to replace it (nothing was overwritten)")
    folder.mkdir(parents=True, exist_ok=True)
    arrays = {f"rep{i}_action_{act['action']}": X[act["start_set"] : act["end_set"] + 1] for i, (_, acts, X) in enumerate(checked) for act in acts}
    meta = {
        "procedure": procedure.name,
        "repetitions": [
            {"session": str(p), "actions": [{k: act[k] for k in ("action", "name", "start_set", "end_set", "start_ns", "end_ns")} for act in acts]}
            for p, acts, _ in checked
        ],
    }
    tmp = folder / f".{JOINTS}.incomplete"
    with tmp.open("wb") as fh:
        np.savez(fh, **arrays)
    tmp.replace(folder / JOINTS)
    _write_json(folder / TEMPLATE, meta)
    return load_template(procedure, root)


def store_thresholds(template: Template, thresholds: dict) -> Template:
    """Write ``thresholds`` (see the module docstring) into the template's ``template.json``."""
    path = template.folder / TEMPLATE
    meta = read_json_object(path, AsmcheckError)
    meta["thresholds"] = thresholds
    _write_json(path, meta)
    return Template(template.folder, template.repetitions, thresholds)


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.incomplete")
    tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)


def _check_thresholds(record: object) -> None:
    """``template.json``'s ``thresholds``: an object whose ``actions`` map action ids to a number ``threshold`` and a ``source``."""
    if not isinstance(record, dict) or not isinstance(record.get("actions"), dict):
        raise TypeError("thresholds: expected an object with the actions' thresholds")
    for a, t in record["actions"].items():
        int(a)
        if not isinstance(t, dict) or not isinstance(t.get("threshold"), (int, float)) or not isinstance(t.get("source"), str):
            raise ValueError(f"thresholds of action {a}: expected a threshold and its source")


def load_template(procedure: Procedure, root: Path | None = None) -> Template | None:
    """The procedure's template, or ``None`` where none is registered."""
    folder = template_dir(procedure, root)
    path = folder / TEMPLATE
    if not path.exists():
        return None
    meta = read_json_object(path, AsmcheckError)
    try:
        if "repetitions" in meta:
            reps = [(Path(r["session"]), {int(act["action"]): act for act in r["actions"]}, f"rep{i}_") for i, r in enumerate(meta["repetitions"])]
        else:  # one session, as written before templates had repetitions
            reps = [(Path(meta["session"]), {int(act["action"]): act for act in meta["actions"]}, "")]
        thresholds = meta.get("thresholds")
        if thresholds is not None:
            _check_thresholds(thresholds)
    except (KeyError, TypeError, ValueError) as exc:
        raise AsmcheckError(path, f"not a template written by asmcheck ({type(exc).__name__}: {exc})") from None
    if not reps:
        raise AsmcheckError(path, "not a template written by asmcheck (no repetitions)")
    keys = [f"{prefix}action_{k}" for _, actions, prefix in reps for k in actions]
    data = read_output_arrays(folder / JOINTS, keys, "register the template again (`asmcheck template add`)")
    repetitions = tuple(Repetition(s, actions, {k: data[f"{prefix}action_{k}"] for k in actions}) for s, actions, prefix in reps)
    return Template(folder, repetitions, thresholds)
