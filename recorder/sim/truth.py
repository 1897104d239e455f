"""The simulator's ground truth of a session: file names, and the readers of ``SESSION/ground_truth/``.

A simulated SESSION (:func:`recorder.sim.station.simulate_session`) holds, besides the streams::

    ground_truth/
      truth.json              options, procedure, duration, frames per stream, deviations, actions,
                              stage changes, operator, clocks
      <view>.<array>.npy      per colour stream one row per written frame, for every name of ARRAYS

A real recording has no ``ground_truth/``. Importing this module pulls numpy and nothing of the
simulator's renderer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recorder.errors import AsmcheckError
from recorder.file_reading import read_json_object

TRUTH_DIR = "ground_truth"
TRUTH_JSON = "truth.json"
ARRAYS = ("time_ns", "joints3d", "joints2d", "visible", "bbox", "stage", "parts", "action")
"""Per-frame arrays of each colour stream: host time (ns), joints ``(21, 3)`` world metres and ``(21, 2)``
px, visibility ``(21,)``, workpiece box ``x0, y0, x1, y1`` px, assembly stage, part mask, action id."""


def truth_dir(session: str | Path) -> Path:
    """``SESSION/ground_truth``."""
    return Path(session) / TRUTH_DIR


def truth_path(session: str | Path) -> Path:
    """``SESSION/ground_truth/truth.json``."""
    return truth_dir(session) / TRUTH_JSON


def array_path(session: str | Path, view: str, array: str) -> Path:
    """``SESSION/ground_truth/<view>.<array>.npy`` (``array`` one of :data:`ARRAYS`)."""
    return truth_dir(session) / f"{view}.{array}.npy"


def view_array(session: str | Path, view: str, array: str) -> np.ndarray | None:
    """One per-frame array of one colour stream (:data:`ARRAYS`); ``None`` where the session has none."""
    path = array_path(session, view, array)
    return np.load(path, allow_pickle=False) if path.is_file() else None


def stage_per_frame(session: str | Path, view: str) -> np.ndarray | None:
    """``(N,)`` int16 true assembly stage of every frame of ``view``; ``None`` without simulator truth."""
    return view_array(session, view, "stage")


def boxes(session: str | Path, view: str) -> np.ndarray | None:
    """``(N, 4)`` true workpiece box ``x0, y0, x1, y1`` px of every frame of ``view`` (NaN where it is not
    in view); ``None`` without simulator truth."""
    return view_array(session, view, "bbox")


def shows_a_stage(parts: np.ndarray) -> np.ndarray:
    """Whether the workpiece shows one of the procedure's stages: ``(N,)`` bool of ``(N,)`` part masks
    (bit ``i``: part ``i + 1`` in place), true where the parts in place are the first ``m`` (stage
    ``m + 1``). After a skipped step, or a step done before the one it follows, the workpiece shows
    none; its true stage counts the leading parts only (``recorder.sim.motion.stage_of``)."""
    parts = np.asarray(parts).astype(np.int64)
    return ((parts + 1) & parts) == 0


def truth_json(session: str | Path) -> dict:
    """``ground_truth/truth.json`` as parsed.

    Raises
    ------
    AsmcheckError
        The session has no simulator truth.
    """
    return read_json_object(truth_path(session), AsmcheckError, "missing: the session has no simulator ground truth")


def truth_deviations(session: str | Path) -> list[dict]:
    """The deviations a simulated session's truth records (``ground_truth/truth.json``); ``[]`` for a
    session without simulator truth (a real recording)."""
    path = truth_path(session)
    if not path.is_file():
        return []
    return list(truth_json(session).get("deviations", []))


def wrong_motion_actions(session: str | Path) -> set[int]:
    """The actions a simulated session's truth marks as done with the wrong motion."""
    return {int(d["action"]) for d in truth_deviations(session) if d.get("mode") == "wrong-motion"}


def load_truth(session: str | Path) -> dict:
    """``ground_truth/truth.json`` of a simulated session, plus ``"arrays"``: per colour stream every
    array of :data:`ARRAYS` as numpy."""
    truth = truth_json(session)
    truth["arrays"] = {name: {key: np.load(array_path(session, name, key), allow_pickle=False) for key in ARRAYS} for name in truth["frames"]}
    return truth
