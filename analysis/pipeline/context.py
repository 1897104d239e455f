"""What a pipeline step gets to work with, and the record of the damaged segments the steps met.

A step that reads frames goes on past a damaged segment (:meth:`recorder.session.Session.readable_frames`:
those frames are missing) and notes it (:meth:`StepContext.note_damage`); the runner keeps what each
step noted in ``analysis/damaged.json`` (``{step: [segment, ...]}``, absent when no step met one), and
the report lists it (:func:`read_damage`).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from recorder.config import Procedure
from recorder.session import Session
from recorder.video import DamagedSegment

DAMAGED = "damaged.json"


def _no_progress(done: int, total: int) -> None:
    return None


@dataclass
class StepContext:
    """The inputs of one step run.

    Attributes
    ----------
    session
        The session being analysed.
    procedure
        Procedure and settings in force (the session's, plus any overrides).
    analysis_dir
        ``SESSION/analysis``.
    progress
        Callback ``(done, total)``; the CLI draws it as a progress bar.
    hand_model
        Explicit MediaPipe model bundle (``--hand-model``), else it is looked up.
    workers
        Processes a step may start (the views of ``keypoints2d``); ``None``: one per CPU.
    damaged
        The damaged segments the step met (:meth:`note_damage`), for the runner to record.
    """

    session: Session
    procedure: Procedure
    analysis_dir: Path
    progress: Callable[[int, int], None] = _no_progress
    hand_model: Path | None = None
    workers: int | None = None
    damaged: list[DamagedSegment] = field(default_factory=list)
    _staged: dict[str, Path] = field(default_factory=dict)

    def note_damage(self, damage: DamagedSegment) -> None:
        """Note a damaged segment the step read past (the ``on_damage`` of ``Session.readable_frames``)."""
        if damage not in self.damaged:
            self.damaged.append(damage)

    def output(self, name: str) -> Path:
        """Where the step writes output ``name``: a temporary path, moved into place only when the
        whole step succeeds (a failed run never destroys earlier results)."""
        tmp = self.analysis_dir / f".{name}.incomplete"
        self._staged[name] = tmp
        return tmp

    def save_npz(self, name: str, **arrays: object) -> None:
        """Write arrays as ``analysis/<name>`` (an ``.npz``), staged like :meth:`output`."""
        import numpy as np

        with self.output(name).open("wb") as fh:
            np.savez(fh, **arrays)

    def commit(self) -> list[Path]:
        """Move every staged output into place; returns the final paths."""
        out = []
        for name, tmp in self._staged.items():
            if not tmp.exists():
                raise RuntimeError(f"step declared output {name!r} but did not write it")
            final = self.analysis_dir / name
            tmp.replace(final)
            out.append(final)
        self._staged.clear()
        return out

    def discard(self) -> None:
        """Remove staged outputs of a failed run."""
        for tmp in self._staged.values():
            tmp.unlink(missing_ok=True)
        self._staged.clear()


def record_damage(session: Session, step: str, damaged: Sequence[DamagedSegment]) -> None:
    """Replace ``step``'s entry of ``analysis/damaged.json`` with ``damaged`` (none: the entry goes)."""
    path = session.analysis_dir / DAMAGED
    record = _read_damage_file(path)
    record.pop(step, None)
    if damaged:
        record[step] = [d.to_json(session.path) for d in damaged]
    if not record:
        path.unlink(missing_ok=True)
        return
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)


def read_damage(analysis_dir: Path) -> list[dict]:
    """Every damaged segment the steps met (``analysis/damaged.json``), once per file, sorted by file;
    its ``lost`` frames span what any step lost of it."""
    by_file: dict[str, dict] = {}
    for entries in _read_damage_file(Path(analysis_dir) / DAMAGED).values():
        for entry in entries:
            known = by_file.setdefault(entry["file"], dict(entry))
            known["lost"] = [min(known["lost"][0], entry["lost"][0]), max(known["lost"][1], entry["lost"][1])]
    return [by_file[f] for f in sorted(by_file)]


def _read_damage_file(path: Path) -> dict[str, list[dict]]:
    from recorder.errors import SessionError

    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return {}
    except json.JSONDecodeError as exc:
        raise SessionError(path, f"not valid JSON ({exc}); delete it and analyse with --force") from None
    if not isinstance(record, dict):
        raise SessionError(path, "expected a JSON object; delete it and analyse with --force")
    return record


def read_output_json(session_path: Path, name: str, missing_hint: str) -> dict:
    """``SESSION/analysis/<name>`` parsed; a missing or broken file raises :class:`SessionError` naming it."""
    from recorder.errors import SessionError

    path = Path(session_path) / "analysis" / name
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SessionError(path, f"missing: {missing_hint}") from None
    except json.JSONDecodeError as exc:
        raise SessionError(path, f"not valid JSON ({exc})") from None
