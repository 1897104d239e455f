"""The score step: each action's similarity to the template's, and why an action or the step is not scored."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from assembly_fakes import PROC
from motion_fakes import motion

from analysis.verdict.score import score_actions
from analysis.verdict.templates import Repetition, Template
from analysis.verdict.thresholds import ActionThreshold, template_thresholds


@pytest.mark.slow
def test_score_actions_with_a_trained_model(tmp_path: Path) -> None:
    """A real (small) Siamese model: the template's own motion kind passes, the other kind fails, too little hand is unscored."""
    from analysis.similarity.model import ModelConfig, score_pairs, train

    rng = np.random.default_rng(5)
    train_m = [motion(k % 2, int(rng.integers(25, 45)), rng) for k in range(40)]
    val_m = [motion(k % 2, int(rng.integers(25, 45)), rng) for k in range(16)]
    result = train(train_m, val_m, dataclasses.replace(ModelConfig(), epochs=4, pairs_per_epoch=256, d_model=32, ff=64), seed=0)

    asked: list[list[tuple[int, int]]] = []  # the motions' lengths of every pair the model was asked for

    class Loaded:  # what load_model returns: .score(motions, pairs)
        def score(self, motions, pairs):
            asked.append([(len(motions[i].joints), len(motions[j].joints)) for i, j in pairs])
            return score_pairs(result.network, motions, pairs, result.config.normalisation)

    a0, a1, a2 = (motion(0, 40, rng).joints, motion(1, 40, rng).joints, motion(0, 40, rng).joints)
    X = np.concatenate([a0, a1, a2, motion(0, 40, rng).joints, motion(0, 40, rng).joints, motion(0, 40, rng).joints])
    X[0:40:2, 18:] = np.nan  # action 1: every other frame set without three fingertip joints (gated depth): still the hand
    X[85:120] = np.nan  # action 3: the hand fused in 5 of 40 frame sets
    X[120:160, 4] = np.nan  # action 4: the thumb tip fused in none
    X[160:180] = np.nan  # action 5: the hand first seen halfway through
    X[216:240] = np.nan  # action 6: seen in its first 40% only, which no repetition shows
    acts = {"actions": [{"action": i + 1, "name": f"a{i + 1}", "start_set": 40 * i, "end_set": 40 * i + 39} for i in range(6)]}
    lengths = [30, 36, 40]
    reps = tuple(Repetition(tmp_path / f"t{i}", {}, {a: motion(0, lengths[i], rng).joints for a in range(1, 7)}) for i in range(3))
    for r in reps:
        r.joints[6][: len(r.joints[6]) // 2] = np.nan  # action 6's repetitions: the hand seen in their second half
    template = Template(tmp_path, reps)
    # a model this small separates well but sits near 0.5: its own validation threshold as the one threshold of every action
    thresholds = {a: ActionThreshold(result.threshold, "setting") for a in range(1, 7)}
    rows = score_actions(PROC, acts, X, template, Loaded(), thresholds)
    assert [r["action"] for r in rows] == [1, 2, 3, 4, 5, 6]
    # action 5 against the second half of each repetition, in each one's own time (pairs 7-9: after actions 1 and 2)
    assert asked[0][6:9] == [(20, 15), (20, 18), (20, 20)] and rows[4]["scored"] and len(rows[4]["per_repetition"]) == 3
    assert not rows[5]["scored"] and rows[5]["reason"] == "not scored: the hand was fused at no time that a template repetition shares for 30% of the action"
    assert rows[0]["hand_share"] == 1.0 and rows[0]["passed"] and rows[0]["similarity"] >= result.threshold and rows[0]["reason"] == ""
    assert len(rows[0]["per_repetition"]) == 3 and rows[0]["similarity"] == pytest.approx(np.median(rows[0]["per_repetition"]), abs=1e-4)
    assert not rows[1]["passed"] and rows[1]["similarity"] < rows[0]["similarity"] and rows[1]["scored"]
    assert rows[1]["reason"] == f"similarity {rows[1]['similarity']:.3g} to the template is below the threshold {result.threshold:.3g} (setting)"
    assert rows[2]["similarity"] is None and not rows[2]["passed"] and not rows[2]["scored"]
    assert rows[2]["reason"] == f"not scored: the hand was fused in 12% of the action's frame sets (needs {PROC.settings.score.min_hand_share:.0%})"
    assert not rows[3]["scored"] and rows[3]["reason"] == "not scored: joint 4 of the hand was fused in none of the action's frame sets"
    # thresholds from the three repetitions alone: each action's leave-one-out similarities, a bound below them
    record = template_thresholds(template, Loaded(), PROC.settings.score, {"folder": "m", "fingerprint": "f", "floor": 0.0})
    assert record["repetitions"] == 3 and sorted(record["actions"]) == ["1", "2", "3", "4", "5", "6"]
    assert asked[-1] == [(15, 18), (15, 20), (18, 15), (18, 20), (20, 15), (20, 18)]  # action 6's pairs: their second halves
    for t in record["actions"].values():
        assert len(t["loo"]) == 3 and t["source"] == "leave-one-out" and 0.0 < t["threshold"] < min(t["loo"])


@pytest.mark.parametrize("missing_key", ["model", "template"])
def test_score_step_is_skipped_with_a_reason(tmp_path: Path, missing_key: str) -> None:
    from analysis.verdict.score import missing
    from recorder.config import default_procedure_path, procedure_from_dict, read_toml

    data = read_toml(default_procedure_path())
    data["settings"]["stages"]["models"] = str(tmp_path)
    data["templates"]["dir"] = str(tmp_path / "templates")
    if missing_key == "template":
        data["settings"]["score"]["model"] = str(tmp_path)
    procedure = procedure_from_dict(data)
    expected = {
        "model": "no similarity model (settings.score.model; train one with `asmcheck train similarity`)",
        "template": f"no template registered for {procedure.name!r} (asmcheck template add S1 S2 S3)",
    }
    assert missing(procedure) == expected[missing_key]
