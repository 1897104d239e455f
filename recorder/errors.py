"""The one exception base class of asmcheck, and its user-facing subclasses.

Library code raises these; only the CLI edge turns them into a one-line message and exit code 2.
They pickle with their path and problem, so one raised in a worker process (a process pool's)
reaches the parent as itself.
"""

from __future__ import annotations

from pathlib import Path


class AsmcheckError(Exception):
    """Base class of every error a user can cause and fix (bad input, missing file, bad setting).

    Parameters
    ----------
    path
        The file or folder the problem is about, or ``None`` when it concerns no file.
    problem
        What is wrong, in one line, without the path.
    """

    exit_code = 2

    def __init__(self, path: str | Path | None, problem: str) -> None:
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(self.message)

    def __reduce__(self) -> tuple[type, tuple[Path | None, str]]:
        """Pickle as ``(class, (path, problem))``: the arguments of ``__init__``, not the message."""
        return type(self), (self.path, self.problem)

    @property
    def message(self) -> str:
        """One line: ``<path>: <problem>``, or the problem alone when no file is involved."""
        return self.problem if self.path is None else f"{self.path}: {self.problem}"


class ConfigError(AsmcheckError):
    """A procedure file or setting is wrong: unknown key, wrong type, value out of range."""


class CalibrationError(AsmcheckError):
    """A rig calibration file is missing, malformed or physically impossible."""


class SessionError(AsmcheckError):
    """A SESSION folder is missing, corrupt or lacks a stream file."""


class ModelError(AsmcheckError):
    """A model folder or weights file is missing, malformed, unsafe to read or does not fit its network."""
