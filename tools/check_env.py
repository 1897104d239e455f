"""Check the installed environment: exactly one OpenCV, the headless build. Exit 1 otherwise."""

from __future__ import annotations

import sys
from importlib import metadata
from pathlib import Path

OPENCV_DISTS = ("opencv-python", "opencv-contrib-python", "opencv-python-headless", "opencv-contrib-python-headless")


def problems() -> list[str]:
    """Everything wrong with the OpenCV installation, as sentences (empty when all is well)."""
    out = []
    installed = []
    for name in OPENCV_DISTS:
        try:
            metadata.distribution(name)
            installed.append(name)
        except metadata.PackageNotFoundError:
            continue
    if installed != ["opencv-python-headless"]:
        out.append(f"expected only opencv-python-headless installed, found {installed or 'none'}")
    try:
        import cv2
    except ImportError as exc:
        return [*out, f"cv2 does not import: {exc}"]
    files = metadata.distribution("opencv-python-headless").files if "opencv-python-headless" in installed else []
    owned = {Path(str(metadata.distribution("opencv-python-headless").locate_file(f))).resolve() for f in files or []}
    if Path(cv2.__file__).resolve() not in owned:
        out.append(f"cv2 imported from {cv2.__file__}, which opencv-python-headless does not own")
    gui = [ln for ln in cv2.getBuildInformation().splitlines() if ln.strip().startswith("GUI:")]
    if not gui or gui[0].split(":", 1)[1].strip() != "NONE":
        out.append(f"cv2 is not the headless build (build information says {gui[0].strip() if gui else 'no GUI line'})")
    return out


def main() -> int:
    found = problems()
    for p in found:
        print(f"check_env: {p}", file=sys.stderr)
    if not found:
        import cv2

        print(f"check_env: cv2 {cv2.__version__} from opencv-python-headless, GUI: NONE")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
