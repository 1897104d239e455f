"""What a pipeline step gets to work with, and the record of the damaged segments the steps met.

A step that reads frames goes on past a damaged segment (:meth:`recorder.session.Session.readable_frames`:
those frames are missing) and notes it (:meth:`StepContext.note_damage`); the runner keeps what each
step noted in ``analysis/damaged.json`` (``{step: [segment, ...]}``, absent when no step met one), and
the report lists it (:func:`read_damage`).
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from recorder.config import Procedure
from recorder.errors import SessionError
from recorder.file_reading import read_json_object
from recorder.session import Session
from recorder.video import DamagedSegment

if TYPE_CHECKING:
    import numpy as np
    import pyarrow as pa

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
    if not path.exists():
        return {}
    try:
        return read_json_object(path, SessionError)
    except SessionError as exc:
        raise SessionError(path, f"{exc.problem}; delete it and analyse with --force") from None


def read_output_json(session_path: Path, name: str, missing_hint: str) -> dict:
    """``SESSION/analysis/<name>`` parsed as a JSON object; a missing or broken file raises
    :class:`SessionError` naming it."""
    return read_json_object(Path(session_path) / "analysis" / name, SessionError, f"missing: {missing_hint}")


def read_output_table(path: Path, missing_hint: str = "run `asmcheck analyze` first") -> pa.Table:
    """A step's Parquet output; a missing, truncated or foreign file raises :class:`SessionError` naming it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path)
    except FileNotFoundError:
        raise SessionError(path, f"missing: {missing_hint}") from None
    except IsADirectoryError:
        raise SessionError(path, "a folder, expected a Parquet file") from None
    except (OSError, pa.ArrowException) as exc:
        raise SessionError(path, f"not a Parquet table ({exc}); analyse the session with --force") from None


def read_output_arrays(path: Path, keys: Sequence[str], missing_hint: str = "run `asmcheck analyze` first") -> dict[str, np.ndarray]:
    """The arrays ``keys`` of a step's ``.npz`` output (or a template's); a missing, truncated or foreign
    file, or one without those arrays, raises :class:`SessionError` naming it."""
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as data:
            absent = [k for k in keys if k not in data.files]
            if absent:
                raise SessionError(path, f"lacks the arrays {', '.join(absent)}; analyse the session with --force")
            return {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise SessionError(path, f"missing: {missing_hint}") from None
    except IsADirectoryError:
        raise SessionError(path, "a folder, expected an .npz file") from None
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
        raise SessionError(path, f"not an .npz archive ({exc}); analyse the session with --force") from None
