"""User errors cross process boundaries: every ``AsmcheckError`` class pickles with its path and problem."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest

from recorder.errors import AsmcheckError, CalibrationError, ConfigError, SessionError
from recorder.record_options import RecorderError
from recorder.sources.base import SourceError


def _classes(cls: type) -> list[type]:
    return [cls, *(c for sub in cls.__subclasses__() for c in _classes(sub))]


@pytest.mark.parametrize("path", [None, Path("/data/s/session.json")])
def test_every_user_error_pickles(path: Path | None) -> None:
    classes = _classes(AsmcheckError)
    assert {ConfigError, CalibrationError, SessionError, SourceError, RecorderError} <= set(classes)
    for cls in classes:
        error = cls(path, "corrupt JSON")
        back = pickle.loads(pickle.dumps(error))
        assert type(back) is cls
        assert (back.path, back.problem, back.message, str(back)) == (path, "corrupt JSON", error.message, str(error))
