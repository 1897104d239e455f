"""Copy the models made by tools/make_demo_models.sh into asmcheck/models/ (stage weights as float16).

.venv/bin/python tools/package_demo_models.py WORKDIR asmcheck/models [--similarity-only]
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import torch


def main() -> None:
    if len(sys.argv) < 3 or sys.argv[3:] not in ([], ["--similarity-only"]):
        sys.exit("usage: package_demo_models.py WORKDIR DEST [--similarity-only]")
    work, dest = Path(sys.argv[1]), Path(sys.argv[2])
    (dest / "similarity").mkdir(parents=True, exist_ok=True)
    for name in ("model.safetensors", "model.json", "calibration.json"):
        shutil.copy(work / "model" / name, dest / "similarity" / name)
    if sys.argv[3:] == ["--similarity-only"]:
        print(f"wrote {dest / 'similarity'}")
        return
    (dest / "stages").mkdir(parents=True, exist_ok=True)
    shutil.copy(work / "single" / "manifest.json", dest / "stages" / "manifest.json")
    for pt in sorted((work / "single").glob("model_*.pt")):
        state = torch.load(pt, map_location="cpu", weights_only=True)
        torch.save({k: v.half() if v.is_floating_point() else v for k, v in state.items()}, dest / "stages" / pt.name)
    print(f"wrote {dest}")


if __name__ == "__main__":
    main()
