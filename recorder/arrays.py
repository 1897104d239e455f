"""Shape checking for array inputs (the one helper every numeric function uses)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def check_shape(name: str, array: np.ndarray, expected: Sequence[int | str | None]) -> np.ndarray:
    """Check ``array.shape`` against ``expected`` and return the array.

    Parameters
    ----------
    name
        The argument's name, used in the error message.
    array
        The array to check.
    expected
        One entry per axis: an int fixes that axis' length; a str (``"N"``, ``"T"``) or ``None``
        accepts any length, and equal strings must have equal lengths.

    Raises
    ------
    ValueError
        With the expected and the actual shape, e.g. ``points_px: expected shape (N, 2), got (5, 3)``.
    """
    shape = np.shape(array)
    ok = len(shape) == len(expected)
    sizes: dict[str, int] = {}
    if ok:
        for got, want in zip(shape, expected):
            if isinstance(want, int) and not isinstance(want, bool):
                ok = got == want
            elif isinstance(want, str):
                ok = sizes.setdefault(want, got) == got
            if not ok:
                break
    if not ok:
        want_txt = "(" + ", ".join("*" if w is None else str(w) for w in expected) + ("," if len(expected) == 1 else "") + ")"
        raise ValueError(f"{name}: expected shape {want_txt}, got {tuple(shape)}")
    return array
