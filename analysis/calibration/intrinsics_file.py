"""The intrinsics-only JSON file (``--intrinsics-only``) and the starting intrinsics of a run (``--initial``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from recorder.errors import CalibrationError
from recorder.file_reading import read_json_object
from recorder.rig import Camera, Rig

INTRINSICS_KIND = "asmcheck intrinsics"


def intrinsics_to_dict(cameras: Sequence[Camera]) -> dict[str, Any]:
    """JSON of intrinsics only (what ``--intrinsics-only`` writes; not a rig: it has no poses)."""
    return {
        "schema_version": 1,
        "kind": INTRINSICS_KIND,
        "cameras": [{"name": c.name, "kind": c.kind, "image_size": [c.width, c.height], "K": c.K.tolist(), "dist": c.dist.tolist()} for c in cameras],
    }


def load_initial_intrinsics(path: str | Path) -> Rig:
    """Starting intrinsics from a rig file or an intrinsics-only file (poses are ignored)."""

    from recorder.rig import load_rig

    path = Path(path)
    data = read_json_object(path, CalibrationError, "initial intrinsics file not found")
    if isinstance(data, dict) and data.get("kind") == INTRINSICS_KIND:
        try:
            cams = tuple(
                Camera(c["name"], c["kind"], c["image_size"][0], c["image_size"][1], c["K"], c["dist"], np.eye(3), np.zeros(3)) for c in data["cameras"]
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(path, f"malformed intrinsics file ({exc})") from None
        return Rig(cams, cams[0].name, source=str(path))  # a container of intrinsics; the poses are not used
    return load_rig(path)


__all__ = ["INTRINSICS_KIND", "intrinsics_to_dict", "load_initial_intrinsics"]
