"""The installed environment and the package layering."""

from __future__ import annotations

import ast
import subprocess
import sys

import pytest
from conftest import REPO


def test_only_headless_opencv_is_installed() -> None:
    import cv2

    r = subprocess.run([sys.executable, str(REPO / "tools" / "check_env.py")], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert (r.returncode, r.stderr) == (0, "")
    assert r.stdout == f"check_env: cv2 {cv2.__version__} from opencv-python-headless, GUI: NONE\n"
    assert "GUI:                           NONE" in cv2.getBuildInformation()


def test_recorder_import_pulls_no_heavy_packages() -> None:
    code = (
        "import sys, recorder.session, recorder.rig, recorder.config, recorder.video;"
        "heavy = [m for m in ('torch', 'ultralytics', 'mediapipe', 'rerun', 'analysis', 'review') if m in sys.modules];"
        "print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == ""


def test_cli_help_pulls_no_heavy_packages() -> None:
    code = "import sys, asmcheck.cli; print(','.join(m for m in ('torch', 'ultralytics', 'mediapipe', 'rerun') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == ""


ALLOWED = {
    "recorder": {"recorder", "calib_data"},
    "analysis": {"recorder", "analysis", "calib_data"},
    "review": {"recorder", "analysis", "review", "calib_data"},
}


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_nothing_imports_upward(package: str) -> None:
    ours = {"recorder", "analysis", "review", "asmcheck", "calib_data"}
    for path in (REPO / package).rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for name in names:
                top = name.split(".")[0]
                assert top not in ours or top in ALLOWED[package], f"{path.relative_to(REPO)} imports {name}"
