"""What a pipeline step gets to work with."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from recorder.config import Procedure
from recorder.session import Session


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
    """

    session: Session
    procedure: Procedure
    analysis_dir: Path
    progress: Callable[[int, int], None] = _no_progress
    hand_model: Path | None = None
    workers: int | None = None
    _staged: dict[str, Path] = field(default_factory=dict)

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


def read_output_json(session_path: Path, name: str, missing_hint: str) -> dict:
    """``SESSION/analysis/<name>`` parsed; a missing or broken file raises :class:`SessionError` naming it."""
    import json

    from recorder.errors import SessionError

    path = Path(session_path) / "analysis" / name
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SessionError(path, f"missing: {missing_hint}") from None
    except json.JSONDecodeError as exc:
        raise SessionError(path, f"not valid JSON ({exc})") from None
