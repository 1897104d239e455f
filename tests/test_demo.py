"""The demo's pieces: the shipped models do what they claim, thresholds and model folders are checked."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from asmcheck.demo import PLAN, SIMILARITY_MODEL, STAGE_MODELS, DemoConfig, check_models, model_threshold
from recorder.errors import AsmcheckError


def test_plan_has_one_test_session_per_deviation() -> None:
    from recorder.sim.motion import DEVIATIONS

    tests = [s for s in PLAN if s.role == "test"]
    assert sorted(s.deviation for s in tests) == sorted(DEVIATIONS)
    assert [s.role for s in PLAN].count("template") == 3  # the template's repetitions: thresholds from leave-one-out
    # none of the demo's operators or seeds made the shipped models (operators 0-11)
    assert all(s.operator >= 12 for s in PLAN) and len({s.seed for s in PLAN}) == len(PLAN)


def test_model_threshold_prefers_the_calibration(tmp_path: Path) -> None:
    (tmp_path / "model.json").write_text(json.dumps({"threshold": 0.4}))
    assert model_threshold(tmp_path) == 0.4
    (tmp_path / "calibration.json").write_text(json.dumps({"threshold": 0.02}))
    assert model_threshold(tmp_path) == 0.02
    (tmp_path / "calibration.json").write_text("{")
    with pytest.raises(AsmcheckError, match=r"calibration\.json: not valid JSON \(line 1, column 2"):
        model_threshold(tmp_path)
    (tmp_path / "calibration.json").write_text(json.dumps({"threshold": "high"}))
    with pytest.raises(AsmcheckError, match=r"calibration\.json: no readable threshold"):
        model_threshold(tmp_path)
    assert model_threshold(SIMILARITY_MODEL) == json.loads((SIMILARITY_MODEL / "calibration.json").read_text())["threshold"]


def test_check_models_names_a_missing_folder(tmp_path: Path) -> None:
    with pytest.raises(AsmcheckError, match="no stage models here"):
        check_models(DemoConfig(stage_models=tmp_path), print)
    with pytest.raises(AsmcheckError, match="no similarity model here"):
        check_models(DemoConfig(similarity_model=tmp_path), print)
    lines: list[str] = []
    assert check_models(DemoConfig(), lines.append) == (STAGE_MODELS, SIMILARITY_MODEL)
    assert lines == [
        f"stage models: {STAGE_MODELS}",
        f"similarity model: {SIMILARITY_MODEL} (calibrated threshold {model_threshold(SIMILARITY_MODEL):g}, the floor)",
    ]


@pytest.mark.slow
def test_shipped_stage_model_reads_rendered_stages() -> None:
    """The shipped classifier on fresh renders (a seed and operator it never saw): the stage of most crops."""
    from analysis.stages.models import StageModels
    from recorder.sim.station import LiveSensor, SimOptions, build_simulation

    models = StageModels(STAGE_MODELS)
    assert models.mode == "single" and models.task == "classify"
    sim = build_simulation(SimOptions(seed=900, scale=0.5, operator=40, fps=10))
    times = np.linspace(0.5, sim.timeline.duration - 0.2, 12)
    right = total = 0
    for cam in sim.rig:
        sensor = LiveSensor(sim, cam.name)
        crops, truth = [], []
        for t in times:
            image, _ = sensor.capture(float(t))
            crops.append(models.prepare(image, cam, sim.procedure))
            truth.append(sim.renderer.render(cam.name, float(t)).stage)
        stage, _ = models.predict(0, np.stack(crops), sim.procedure.settings.stages.tta)  # as the stages step reads them
        right += int(np.sum(stage == np.array(truth)))
        total += len(truth)
    assert right / total >= 0.75, f"{right}/{total} crops classified right"


@pytest.mark.slow
def test_shipped_similarity_model_tells_wrong_motions_apart() -> None:
    """On the simulator's motion model (noisy, as fused keypoints): same action done right scores above the same action done wrong."""
    from analysis.similarity.model import load_model
    from analysis.similarity.motion_data import simulated_motions

    model = load_model(SIMILARITY_MODEL)
    motions = simulated_motions(40, seed=77)
    rows, same = [], []
    by_label: dict[str, list[int]] = {}
    for i, m in enumerate(motions):
        by_label.setdefault(m.action, []).append(i)
    for label, idx in by_label.items():
        if label.endswith("-wrong-motion"):
            continue
        correct = idx
        wrong = by_label.get(f"{label}-wrong-motion", [])
        for a, b in zip(correct[::2], correct[1::2]):
            rows.append((a, b))
            same.append(True)
        for w, c in zip(wrong, correct):
            rows.append((w, c))
            same.append(False)
    scores = model.score(motions, np.array(rows))
    same = np.array(same)
    assert same.sum() >= 20 and (~same).sum() >= 10
    pos, neg = scores[same], scores[~same]
    auc = float(np.mean(pos[:, None] > neg[None, :]))
    assert auc >= 0.95, f"ROC-AUC {auc:.3f}"  # 0.998 measured; the margin is for other CPUs' float rounding
