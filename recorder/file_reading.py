"""Reading a user's or a session's text and JSON files: every problem one :class:`AsmcheckError` naming the file.

A missing file, a folder where a file should be, bytes that are not UTF-8, broken JSON and JSON of
the wrong shape each become ``<file>: <problem>`` in the subclass the caller names (a rig file's
:class:`~recorder.errors.CalibrationError`, a session file's :class:`~recorder.errors.SessionError`, ...).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from recorder.errors import AsmcheckError


def read_text(path: str | Path, error: type[AsmcheckError], missing: str = "missing") -> str:
    """The UTF-8 text of ``path``.

    Raises
    ------
    error
        ``<path>: <missing>`` if it does not exist; a folder, unreadable or not UTF-8 text otherwise.
    """
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(path, missing) from None
    except IsADirectoryError:
        raise error(path, "a folder, expected a file") from None
    except OSError as exc:
        raise error(path, f"cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise error(path, f"not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start})") from None


def parse_json(text: str, path: Path, error: type[AsmcheckError]) -> Any:
    """``text`` (read from ``path``) parsed as JSON; an empty or broken text raises ``error`` naming ``path``."""
    if not text.strip():
        raise error(path, "empty, expected JSON")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(path, f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None


def read_json(path: str | Path, error: type[AsmcheckError], missing: str = "missing") -> Any:
    """``path`` parsed as JSON; any problem (see :func:`read_text`, :func:`parse_json`) raises ``error``."""
    path = Path(path)
    return parse_json(read_text(path, error, missing), path, error)


def json_kind(value: Any) -> str:
    """The JSON name of a parsed value's type, e.g. ``"a list"``."""
    kinds = {dict: "an object", list: "a list", str: "a string", bool: "a boolean", int: "a number", float: "a number", type(None): "null"}
    return kinds.get(type(value), type(value).__name__)


def read_json_object(path: str | Path, error: type[AsmcheckError], missing: str = "missing") -> dict[str, Any]:
    """``path`` parsed as a JSON object; anything else (a list, a number, broken JSON) raises ``error``."""
    data = read_json(path, error, missing)
    if not isinstance(data, dict):
        raise error(path, f"expected a JSON object, got {json_kind(data)}")
    return data
