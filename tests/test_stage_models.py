"""Stage classifiers: fixture crops, the group's cells, a real (tiny, offline) ultralytics training."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from analysis.stage_models import StageModels, cells, crop, fixture_roi, session_samples, train_stage_models
from recorder.config import load_procedure
from recorder.errors import AsmcheckError
from recorder.rig import default_rig, project


def test_cells_cover_neighbouring_stages() -> None:
    assert cells(6, "single") == {0: [1, 2, 3, 4, 5, 6]}
    group = cells(6, "group")
    assert group[1] == [1, 2] and group[3] == [2, 3, 4] and group[6] == [5, 6]


def test_fixture_roi_contains_the_fixture() -> None:
    proc = load_procedure()
    for cam in default_rig():
        x0, y0, x1, y1 = fixture_roi(cam, proc)
        c = project(cam, np.array([proc.fixture.center_m]))[0]
        assert x0 < c[0] < x1 and y0 < c[1] < y1
        assert 0 <= x0 < x1 <= cam.width and 0 <= y0 < y1 <= cam.height
        assert abs((x1 - x0) - (y1 - y0)) <= 2 or x0 == 0 or y0 == 0 or x1 == cam.width or y1 == cam.height
    assert crop(np.zeros((100, 200, 3), np.uint8), (10, 10, 60, 60), 32).shape == (32, 32, 3)


@pytest.fixture(scope="module")
def tiny_sessions(tmp_path_factory) -> list[Path]:
    from recorder.sim.station import SimOptions, simulate_session

    root = tmp_path_factory.mktemp("stages")
    return [simulate_session(root / f"s{i}", SimOptions(seed=30 + i, operator=i, scale=0.2, fps=2.0)).path for i in range(2)]


def test_tiny_group_trains_offline_and_loads_weights_only(tiny_sessions, tmp_path: Path) -> None:
    proc = load_procedure()
    assert {s.stage for s in session_samples(tiny_sessions[0], 1)} == {1, 2, 3, 4, 5, 6}
    manifest = train_stage_models(tiny_sessions, tmp_path / "group", proc, mode="group", epochs=1, imgsz=64, stride=2, batch=16)
    assert set(manifest["cells"]) == {"1", "2", "3", "4", "5", "6"} and manifest["cells"]["3"]["classes"] == [2, 3, 4]
    models = StageModels(tmp_path / "group")
    stage, conf = models.predict(3, np.zeros((4, 64, 64, 3), np.uint8))
    assert stage.shape == (4,) and set(stage) <= {2, 3, 4} and np.all((conf > 0) & (conf <= 1))
    with pytest.raises(AsmcheckError, match="already exists and is not empty"):
        train_stage_models(tiny_sessions, tmp_path / "group", proc, mode="group", epochs=1, imgsz=64)
    with pytest.raises(AsmcheckError, match="need more than 1 session"):
        train_stage_models(tiny_sessions[:1], tmp_path / "x", proc)
