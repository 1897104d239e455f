"""Operator keys typed at the terminal, as commands to a running :class:`~recorder.capture.Recorder`."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

from recorder.capture import Recorder


@dataclass
class TerminalKeys:
    """Turn lines typed at the terminal into recorder commands: Enter = next, ``q`` = stop."""

    recorder: Recorder
    lines: Any = None
    thread: threading.Thread | None = field(default=None, init=False)

    def start(self) -> None:
        """Read lines in a background thread."""
        self.thread = threading.Thread(target=self._read, name="keys", daemon=True)
        self.thread.start()

    def _read(self) -> None:
        for line in self.lines:
            self.recorder.commands.put("stop" if line.strip().lower() in ("q", "quit", "stop") else "next")
        # End of input (no terminal): keys can no longer be read; recording goes on until a signal or the duration.


__all__ = ["TerminalKeys"]
