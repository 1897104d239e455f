"""Action similarity: FPHA loading, normalisation, DTW, pairs and metrics, a small real training run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_DATA, run_main
from motion_fakes import motion, write_fpha

from analysis.similarity.features import Normalisation, best_threshold, draw_pairs, dtw_distance, features, pair_metrics, resample
from analysis.similarity.motion_data import load_fpha, read_fpha_skeleton
from recorder.errors import AsmcheckError

FPHA = SHARED_DATA / "fpha"


def test_fpha_reader_maps_joints_and_units(tmp_path: Path, caplog) -> None:
    rng = np.random.default_rng(0)
    motions = [motion(k % 2, 30, rng, subject=f"Subject_{1 + k // 4}") for k in range(8)]
    write_fpha(tmp_path, motions)
    empty = tmp_path / "Hand_pose_annotation_v1" / "Subject_1" / "action0" / "99"
    empty.mkdir()
    (empty / "skeleton.txt").write_text("")
    loaded = load_fpha(tmp_path)
    assert len(loaded) == 8 and any("empty" in r.message for r in caplog.records)
    by_source = {Path(m.source).parent.name: m for m in loaded}
    np.testing.assert_allclose(by_source["0"].joints, motions[0].joints, atol=1e-6)
    assert {m.subject for m in load_fpha(tmp_path, ["Subject_2"])} == {"Subject_2"}
    with pytest.raises(AsmcheckError, match="expected 64 values"):
        bad = tmp_path / "bad.txt"
        bad.write_text("0 1 2 3\n")
        read_fpha_skeleton(bad)


@pytest.mark.skipif(not FPHA.is_dir(), reason=f"FPHA annotations not found at {FPHA}")
def test_real_fpha_hand_has_plausible_bones() -> None:
    motions = load_fpha(FPHA, ["Subject_1"])
    assert len(motions) > 150 and len({m.action for m in motions}) == 45
    j = motions[0].joints
    palm = np.linalg.norm(j[:, 9] - j[:, 0], axis=1).mean()  # wrist - middle MCP, metres
    phalanx = np.linalg.norm(j[:, 6] - j[:, 5], axis=1).mean()  # index MCP - PIP
    assert 0.06 < palm < 0.11 and 0.025 < phalanx < 0.06


def test_normalisation_invariances() -> None:
    rng = np.random.default_rng(1)
    m = motion(1, 40, rng).joints
    norm = Normalisation()
    f, mask = features(m, norm)
    assert f.shape == (norm.frames, 63) and mask.all()
    a = np.radians(35)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    shifted = 1.3 * m + np.array([1.0, -2.0, 0.5])  # scaled and moved: the default drops both
    np.testing.assert_allclose(features(shifted, norm)[0], f, atol=1e-4)
    turned = Normalisation(rotate=True)  # the palm frame also drops the orientation
    moved = 1.3 * (m @ R.T) + np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(features(moved, turned)[0], features(m, turned)[0], atol=1e-4)
    assert not np.allclose(features(moved, norm)[0], f, atol=1e-2)  # without it, orientation counts
    padded, pmask = features(m, Normalisation(frame="wrist", scale=False, rotate=False, length="pad", frames=100))
    assert pmask.sum() == 40 and np.all(padded[40:] == 0) and np.allclose(padded[:40, :3], 0)  # wrist row is zero
    gappy = m.copy()
    gappy[5:8, 3] = np.nan
    assert np.all(np.isfinite(features(gappy, norm)[0]))
    np.testing.assert_allclose(resample(np.arange(5.0)[:, None], 9)[:, 0], np.linspace(0, 4, 9))


def test_dtw_pairs_and_metrics() -> None:
    rng = np.random.default_rng(2)
    x = np.cumsum(rng.normal(size=(1, 32, 3)), axis=1)
    warped = resample(resample(x[0], 20), 32)[None]  # the same path at another speed
    other = np.cumsum(rng.normal(size=(1, 32, 3)), axis=1)
    d = dtw_distance(np.concatenate([x, x, x]), np.concatenate([x, warped, other]))
    assert d[0] == 0 and d[1] < d[2]
    labels = ["a"] * 5 + ["b"] * 5 + ["c"]
    pairs = draw_pairs(labels, 200, np.random.default_rng(0))
    lab = np.array(labels)
    assert pairs[:, 2].sum() == 100 and np.all(pairs[:, 0] != pairs[:, 1])
    assert np.all((lab[pairs[:, 0]] == lab[pairs[:, 1]]) == pairs[:, 2].astype(bool))
    # the verdict's pairs: a share of the different pairs set an action against its own wrong motion
    labels = ["1"] * 6 + ["1-wrong-motion"] * 3 + ["2"] * 6
    lab = np.array(labels)
    for share, lo, hi in ((0.0, 0, 60), (0.7, 120, 160), (1.0, 200, 200)):
        pairs = draw_pairs(labels, 400, np.random.default_rng(1), wrong_share=share)
        diff = pairs[pairs[:, 2] == 0]
        own = np.sum(np.char.replace(lab[diff[:, 0]], "-wrong-motion", "") == np.char.replace(lab[diff[:, 1]], "-wrong-motion", ""))
        assert len(diff) == 200 and lo <= own <= hi, (share, own)
        assert np.all((lab[pairs[:, 0]] == lab[pairs[:, 1]]) == pairs[:, 2].astype(bool))
    assert np.array_equal(draw_pairs(["a", "a", "b"], 10, np.random.default_rng(0), 0.7), draw_pairs(["a", "a", "b"], 10, np.random.default_rng(0)))
    scores = np.array([0.9, 0.8, 0.3, 0.1])
    same = np.array([1, 1, 0, 0])
    th = best_threshold(scores, same)
    assert 0.3 < th < 0.8 and pair_metrics(scores, same, th) == {"accuracy": 1.0, "f1": 1.0, "auc": 1.0, "threshold": th}
    assert pair_metrics(np.array([0.5, 0.5]), np.array([1, 0]), 0.4)["auc"] == 0.5


@pytest.mark.slow
def test_training_learns_and_the_saved_model_scores_the_same(tmp_path: Path) -> None:
    import dataclasses

    from analysis.similarity.model import ModelConfig, load_model, save_model, score_pairs, train

    rng = np.random.default_rng(3)
    train_m = [motion(k % 2, int(rng.integers(25, 45)), rng) for k in range(40)]
    val_m = [motion(k % 2, int(rng.integers(25, 45)), rng) for k in range(16)]
    cfg = dataclasses.replace(ModelConfig(), epochs=4, pairs_per_epoch=256, d_model=32, ff=64)
    result = train(train_m, val_m, cfg, seed=0)
    assert result.val["accuracy"] >= 0.9 and len(result.history) == 4
    # the last epoch's weights are kept, at the pair head's decision boundary: nothing is chosen on validation pairs
    assert result.threshold == 0.5 and result.val == {k.removeprefix("val_"): v for k, v in result.history[-1].items() if k.startswith("val_")}
    with pytest.raises(ValueError, match="at least 1"):
        train(train_m, val_m, dataclasses.replace(cfg, epochs=0), seed=0)
    save_model(tmp_path / "m", result)
    with pytest.raises(AsmcheckError, match="not empty"):
        save_model(tmp_path / "m", result)
    model = load_model(tmp_path / "m")
    pairs = draw_pairs([m.action for m in val_m], 40, np.random.default_rng(1))
    np.testing.assert_allclose(model.score(val_m, pairs), score_pairs(result.network, val_m, pairs, cfg.normalisation), atol=1e-6)
    assert (tmp_path / "m" / "model.safetensors").read_bytes()[:8] != b"\x80\x02\x8a\x0a"  # not a pickle


@pytest.mark.slow
def test_train_and_eval_similarity_commands(tmp_path: Path, cli) -> None:
    rng = np.random.default_rng(4)
    write_fpha(tmp_path / "fpha", [motion(k % 2, 30, rng, subject=f"Subject_{1 + k // 10}") for k in range(30)])
    r = cli("train", "similarity", "--data", f"fpha:{tmp_path / 'fpha'}", "--out", tmp_path / "model", "--epochs", "2")
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "model" / "model.json").read_text())
    assert meta["config"]["epochs"] == 2
    r = cli("eval", "similarity", "--model", tmp_path / "model", "--data", f"fpha:{tmp_path / 'fpha' / 'Hand_pose_annotation_v1'}", "--pairs", "50")
    assert r.exit_code == 0, r.output
    first = r.stdout.splitlines()[0]
    assert first.startswith("accuracy: ") and 0.0 <= float(first.split()[1]) <= 1.0 and "DTW" in r.stdout
    r = cli("bench", "similarity", "--model", tmp_path / "model", "--data", f"fpha:{tmp_path / 'fpha'}", "--pairs", "40")
    assert r.exit_code == 0, r.output
    assert r.stdout.splitlines()[-1].startswith("similarity: ") and "DTW baseline" in r.stdout
    r = cli("train", "similarity", "--data", f"fpha:{tmp_path / 'fpha'}", "--out", tmp_path / "none", "--epochs", "0")
    assert r.exit_code == 2 and "--epochs" in r.output and not (tmp_path / "none").exists()  # a model is its last epoch: at least one
    r = cli("eval", "similarity", "--data", f"fpha:{tmp_path / 'nowhere'}")
    assert isinstance(r.exception, AsmcheckError) and str(r.exception) == f"{tmp_path / 'nowhere'}: not a folder"


@pytest.mark.slow
def test_simulated_motions_follow_the_simulator_truth() -> None:
    """sim:N motions: one per executed action, cut around grasp..release, noisy, wrong-motion actions labelled apart."""
    from analysis.similarity.motion_data import CUT_LAG_S, CUT_LEAD_S, SimulatedNoise, simulated_motions
    from analysis.verdict.motion_sources import load_data, parse_data_spec
    from recorder.config import load_procedure
    from recorder.sim.motion import OperatorStyle, action_windows, build_timeline, hand_joints
    from recorder.sim.scene import Station

    procedure = load_procedure()
    motions = simulated_motions(12, seed=3)
    labels = {m.action for m in motions}
    assert {"1", "2", "3", "4", "5"} <= labels and any(lab.endswith("-wrong-motion") for lab in labels)
    assert len({m.subject for m in motions}) == 12
    for m in motions:
        assert m.joints.ndim == 3 and m.joints.shape[1:] == (21, 3) and len(m.joints) >= 2
        assert np.all(np.isfinite(m.joints[[0, -1]]))  # gaps are NaN frames inside the action, never at its ends
    # deterministic for a seed, different for another
    again = simulated_motions(12, seed=3)
    assert all(np.array_equal(a.joints, b.joints, equal_nan=True) for a, b in zip(motions, again))
    assert any(np.isnan(m.joints).any() for m in motions)
    assert not np.array_equal(simulated_motions(12, seed=4)[0].joints, motions[0].joints)
    # training draws fresh fusion-like noise on a simulated motion's true hand every epoch
    from analysis.similarity.model import _augment

    m = motions[0]
    assert m.clean is not None and m.noise is not None and m.clean.shape == m.joints.shape and np.all(np.isfinite(m.clean))
    a, b = (_augment(m, np.random.default_rng(k)) for k in (0, 1))
    assert not np.allclose(a[0], b[0]) and np.isfinite(a[[0, -1]]).all()
    # a fused action whose fingertip was seen in two frame sets only still jitters into a usable motion
    sparse = m.clean.copy()
    sparse[1:-1, 8] = np.nan
    from analysis.similarity.motion_data import Motion

    for k in range(20):
        features(_augment(Motion(sparse, "1", "s", "s"), np.random.default_rng(k)), Normalisation())
    # without noise and drops, the motion is the simulator's true hand over the action's window
    quiet = SimulatedNoise(wrist_mm=0, joint_mm=0, bias_mm=0, burst_rate=0, gap_rate=0, cut_s=0)
    clean = simulated_motions(2, seed=3, noise=quiet, wrong_share=0.0)
    station = Station.build(procedure, np.random.default_rng([3, 0, 2]))
    timeline = build_timeline(procedure, station, OperatorStyle.sample(0), "none", np.random.default_rng([3, 0, 3]))
    action, _, start, end = action_windows(timeline, lead_s=CUT_LEAD_S, lag_s=CUT_LAG_S)[0]
    assert clean[0].action == str(action) == "1"
    np.testing.assert_allclose(clean[0].joints, hand_joints(timeline, np.arange(start, end, 0.1)))
    assert len(load_data("sim:2")) == 10
    assert parse_data_spec("sim:300") == ("sim", "300")
    for bad in ("sim:x", "sim:1", "simulated:3"):
        with pytest.raises(AsmcheckError, match="--data"):
            parse_data_spec(bad)


def test_eval_similarity_with_too_few_actions_is_one_line(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    write_fpha(tmp_path / "fpha", [motion(0, 20, rng, subject="Subject_1") for _ in range(4)])
    r = run_main("eval", "similarity", "--data", f"fpha:{tmp_path / 'fpha'}", "--protocol", "a", "--epochs", "1")  # the console script's entry point
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.splitlines()[-1] == (
        "asmcheck: error: too few actions to pair: 4 sequence(s) of 1 action(s); need two actions, one of them with two sequences"
    )


@pytest.mark.slow
def test_leave_one_subject_out_holds_out_each_subject() -> None:
    import dataclasses

    from analysis.similarity.evaluation import protocol_loso, table_lines
    from analysis.similarity.model import ModelConfig

    rng = np.random.default_rng(6)
    motions = [motion(k % 2, 30, rng, subject=f"Subject_{1 + k // 12}") for k in range(36)]
    cfg = dataclasses.replace(ModelConfig(), epochs=1, pairs_per_epoch=128, d_model=16, ff=32)
    result = protocol_loso(motions, 40, 0, cfg)
    rows = {r["method"]: r for r in result["rows"]}
    folds = [rows[f"  held out Subject_{i}"]["accuracy"] for i in (1, 2, 3)]
    assert result["subjects"] == ["Subject_1", "Subject_2", "Subject_3"]
    assert rows["Siamese Transformer, mean over held-out subjects"]["accuracy"] == pytest.approx(np.mean(folds))
    assert rows["Siamese Transformer, worst held-out subject"]["accuracy"] == min(folds)
    lines = table_lines(result)
    assert lines[0] == f"accuracy: {np.mean(folds):.3f}" and any("DTW, mean over held-out subjects" in ln for ln in lines)


def test_a_frame_with_most_joints_fused_has_the_hand() -> None:
    """A hand placed by one view and the depth misses a few gated joints: the frame still counts, the
    span keeps it, and a joint fused in no frame makes the motion unscorable."""
    from analysis.similarity.motion_data import fused_count, fused_span, hand_frames, scorable, unfused_joints

    X = np.random.default_rng(0).normal(size=(10, 21, 3))
    X[:2] = np.nan  # no hand
    X[2, 17:] = np.nan  # 17 of 21 joints: the hand
    X[3, 16:] = np.nan  # 16 of 21: not
    X[9, 0, 1] = np.nan  # one coordinate missing: the joint is not fused
    assert hand_frames(X).tolist() == [False, False, True, False, True, True, True, True, True, True]
    assert fused_count(X) == 7 and len(fused_span(X)) == 8 and scorable(X)
    X[2:, 20] = np.nan  # the little fingertip never fused
    assert fused_count(X) == 7 and unfused_joints(X).tolist() == [20] and not scorable(X)


def test_two_motions_are_compared_over_the_time_both_have_the_hand() -> None:
    """A hand first seen halfway through its action is cut against the second half of a fully seen
    repetition, each in its own time; a gap in one is blanked in the other too; motions that share
    no such time give empty cuts."""
    from analysis.similarity.motion_data import common_spans, hand_frames

    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(20, 21, 3)), rng.normal(size=(40, 21, 3))
    a[:10] = np.nan  # seen from share 0.5 of its action
    b[36:] = np.nan  # seen up to share 0.9
    b[28:32] = np.nan  # and not at shares 0.7 to 0.8
    ca, cb, shared = common_spans(a, b)
    assert shared == pytest.approx(0.3)  # shares 0.5-0.7 and 0.8-0.9
    np.testing.assert_array_equal(hand_frames(ca), [True] * 4 + [False] * 2 + [True] * 2)  # a[10:18], its frames 14-15 blanked
    np.testing.assert_array_equal(ca[:4], a[10:14])
    np.testing.assert_array_equal(hand_frames(cb), [True] * 8 + [False] * 4 + [True] * 4)  # b[20:36]
    np.testing.assert_array_equal(cb[:8], b[20:28])
    b[16:] = np.nan  # now seen up to share 0.4 only
    ca, cb, shared = common_spans(a, b)
    assert shared == 0.0 and len(ca) == 0 and len(cb) == 0
