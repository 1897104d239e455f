"""Copy the models made by tools/make_demo_models.sh into asmcheck/models/ (stage weights as float16).

.venv/bin/python tools/package_demo_models.py WORKDIR asmcheck/models [--similarity-only]
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("work", type=Path, help="WORKDIR of tools/make_demo_models.sh")
    parser.add_argument("dest", type=Path, help="the package's models folder, e.g. asmcheck/models")
    parser.add_argument("--similarity-only", action="store_true", help="copy the similarity model alone (the stage classifier was not trained)")
    args = parser.parse_args()
    work, dest = args.work, args.dest
    (dest / "similarity").mkdir(parents=True, exist_ok=True)
    for name in ("model.safetensors", "model.json", "calibration.json"):
        shutil.copy(work / "model" / name, dest / "similarity" / name)
    if args.similarity_only:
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
