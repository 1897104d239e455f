"""Stage classifiers: fixture crops, the group's cells, a real (tiny, offline) ultralytics training."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import HAVE_HAND_MODEL, REPO

from analysis.stages.datasets import cell_items, crop, fixture_roi
from analysis.stages.labels import LABELS_FILE, session_samples
from analysis.stages.models import StageModels, cells
from analysis.stages.training import train_stage_models
from recorder.config import load_procedure
from recorder.errors import AsmcheckError
from recorder.rig import default_rig, project
from recorder.sim.truth import TRUTH_DIR, stage_per_frame


def sequence_lookup(seq: np.ma.MaskedArray):
    """``consensus_at(k, t)`` for :func:`analysis.stages.timeline.run_state_machine` over one precomputed ``(T,)`` consensus."""
    return lambda k, t: None if np.ma.getmaskarray(seq)[t] else int(np.ma.getdata(seq)[t])


def test_cells_cover_neighbouring_stages() -> None:
    assert cells(6, "single") == {0: [1, 2, 3, 4, 5, 6]}
    group = cells(6, "group")
    assert group[1] == [1, 2] and group[3] == [2, 3, 4] and group[6] == [5, 6]


def test_cell_items_label_the_other_stages_as_before_or_after() -> None:
    items = [(Path(f"s{st}_{i}.png"), st, None) for st in range(1, 7) for i in range(10 if st != 6 else 4)]
    near = cell_items(items, [2, 3, 4])
    assert [st for _, st, _ in near] == [2] * 10 + [3] * 10 + [4] * 10 and near == [it for it in items if it[1] in (2, 3, 4)]
    wide = cell_items(items, [2, 3, 4], "all")
    assert wide[:30] == near
    far = wide[30:]
    assert [st for _, st, _ in far] == [2] * 5 + [4] * 5  # half of the end stage's 10 images
    assert {p.name[:2] for p, st, _ in far if st == 2} == {"s1"} and {p.name[:2] for p, st, _ in far if st == 4} == {"s5", "s6"}  # spread over 5 and 6
    assert len({p for p, _, _ in wide}) == len(wide)
    assert cell_items(items, [5, 6], "all")[-5:] == [(p, 5, None) for p, _, _ in cell_items(items, [5, 6], "all")[-5:]]
    assert len(cell_items(items, [5, 6], "all")) == 14 + 5 and len(cell_items(items, [1, 2], "all")) == 20 + 5
    with pytest.raises(AsmcheckError, match="--cell-images 'far'"):
        cell_items(items, [2, 3, 4], "far")


@pytest.mark.slow
def test_every_stride_th_labelled_frame_is_sampled(tiny_sessions) -> None:
    samples = session_samples(tiny_sessions[0], 3, 6)
    truth = stage_per_frame(tiny_sessions[0], "kinect")
    kinect = [s for s in samples if s.view == "kinect"]
    assert [s.frame for s in kinect] == [i for i in range(0, len(truth), 3) if truth[i] > 0]
    assert [s.stage for s in kinect] == [int(truth[s.frame]) for s in kinect]


class LeftOrRight:
    """A classifier of 3 classes with the interface of ultralytics' ``ClassificationModel`` in eval
    mode (``net(x)[0]``: ``(N, 3)`` softmax): brighter left half -> class 0, right half -> class 2.
    A tiny trained yolov8n-cls reads nearly every input alike, so it cannot show the mirror average."""

    def __call__(self, x):
        import torch

        w = x.shape[-1] // 2
        d = 20.0 * (x[..., :w].mean(dim=(1, 2, 3)) - x[..., w:].mean(dim=(1, 2, 3)))
        logits = torch.stack([d, torch.zeros_like(d), -d], dim=1)
        return logits.softmax(dim=1), logits


@pytest.mark.slow
def test_test_time_flip_averages_each_crop_and_its_mirror_image() -> None:
    models = StageModels.__new__(StageModels)  # the loaded state of a group with one cell over stages 2-4 (no weights file needed)
    models.task, models.n_stages, models.models = "classify", 6, {3: (LeftOrRight(), [2, 3, 4])}
    x = np.zeros((2, 64, 64, 3), np.uint8)
    x[0, :, :16] = 200  # a bright strip at the left edge
    x[1, :, 40:] = 90  # a dimmer one at the right
    plain, mirrored = models.scores(3, x, "none"), models.scores(3, x[:, :, ::-1], "none")
    assert plain[0].argmax() == 1 and mirrored[0].argmax() == 3 and plain[1].argmax() == 3  # stage 2 (class 0) for a bright left, stage 4 for a right
    flip = models.scores(3, x, "flip")
    np.testing.assert_allclose(flip, 0.5 * (plain + mirrored), atol=1e-6)
    np.testing.assert_allclose(models.scores(3, x[:, :, ::-1], "flip"), flip, atol=1e-6)  # a mirrored view reads the same
    np.testing.assert_allclose(flip.sum(axis=1), 1.0, atol=1e-6)
    assert np.all(flip[:, [0, 4, 5]] == 0)  # stages the cell does not know
    stage, conf = models.predict(3, x, "flip")
    np.testing.assert_array_equal(stage, flip.argmax(axis=1) + 1)
    np.testing.assert_allclose(conf, flip.max(axis=1))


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


@pytest.mark.slow
def test_tiny_group_trains_offline_and_loads_weights_only(tiny_sessions, tmp_path: Path) -> None:
    proc = load_procedure()
    assert {s.stage for s in session_samples(tiny_sessions[0], 1, 6)} == {1, 2, 3, 4, 5, 6}
    single = train_stage_models(tiny_sessions, tmp_path / "single", proc, mode="single", epochs=1, imgsz=64, stride=2, batch=16)
    assert set(single["cells"]) == {"0"} and single["cells"]["0"]["classes"] == [1, 2, 3, 4, 5, 6]
    manifest = train_stage_models(
        tiny_sessions, tmp_path / "group", proc, mode="group", imgsz=64, stride=2, batch=16, base_model=tmp_path / "single", cell_epochs=1, cell_images="all"
    )
    assert set(manifest["cells"]) == {"1", "2", "3", "4", "5", "6"} and manifest["cells"]["3"]["classes"] == [2, 3, 4]
    from analysis.stages.ultralytics_env import ultralytics_config_dir

    assert os.environ["YOLO_CONFIG_DIR"] == str(ultralytics_config_dir()) and ultralytics_config_dir().is_dir()  # not in the removed temp dir
    assert manifest["sampling"] == {"stride": 2}
    assert manifest["cell_images"] == "all" and manifest["cells"]["3"]["other_stage_images"] > 0 and manifest["cells"]["2"]["other_stage_images"] > 0
    assert manifest["base_model"]["folder"] == str(tmp_path / "single")  # the single model every cell started from
    assert {c["epochs"] for c in manifest["cells"].values()} == {1}  # cell_epochs, not the group's default 8
    models = StageModels(tmp_path / "group")
    stage, conf = models.predict(3, np.zeros((4, 64, 64, 3), np.uint8), "none")
    assert stage.shape == (4,) and set(stage) <= {2, 3, 4} and np.all((conf > 0) & (conf <= 1))
    with pytest.raises(ValueError, match="tta: expected one of flip, none, got 'rotate'"):
        models.scores(3, np.zeros((1, 64, 64, 3), np.uint8), "rotate")
    # the lazy inference (only the cells around the active stage run, in chunks) reads what the models give on every input
    from analysis.pipeline.sync import match_frame_sets
    from analysis.stages.evaluation import evaluate_session
    from analysis.stages.inference import infer, prepare_views, read_stage, window_cells
    from recorder.session import open_session

    session = open_session(tiny_sessions[1])
    names = [n for n, i in session.streams.items() if i.spec.kind == "colour"]
    sets = match_frame_sets({n: session.timestamps(n).host_time_ns for n in names}, {n: session.streams[n].spec.fps for n in names})
    inputs, have, chosen, _ = prepare_views(session, proc, models, sets, 2)
    asked: list[str] = []  # the tta each call of the models was given (the tiny models read mirror images nearly alike)

    def spy(on: StageModels) -> None:
        real = on.scores
        on.scores = lambda cell, images, tta: (asked.append(tta), real(cell, images, tta))[1]

    spy(models)
    for combine, tta, cells_per_stage in (("active", "flip", 1), ("neighbours", "none", 3), ("neighbours", "flip", 3)):
        settings = dataclasses.replace(proc.settings.stages, every=2, combine=combine, tta=tta)
        asked.clear()
        timeline, cells = infer(models, inputs, have, chosen, len(sets), settings)
        assert asked and set(asked) == {tta}
        direct = {c: np.stack([models.scores(c, x, tta) for x in inputs]) for c in models.models}  # (V, J, n_stages) on every input
        at = [(int(k), cells.col[t]) for t, k in enumerate(timeline.used)]
        want = np.stack([read_stage(k, {c: direct[c][:, j] for c in window_cells(models, k, combine)}, combine)[0] for k, j in at], 1)
        np.testing.assert_array_equal(np.ma.getdata(cells.views_over(timeline.used)[0]), want)
        assert 0 < cells.evaluated <= have.sum() * cells_per_stage * (1 + len(timeline.transitions))
        np.testing.assert_array_equal(timeline.active, evaluate_session(models, tiny_sessions[1], proc, settings).active)
    if HAVE_HAND_MODEL:  # the live view reads the views as the stages step does (active stage 1 at the start)
        from analysis.pipeline.live_analysis import LiveAnalysis

        live = LiveAnalysis(session.rig(), proc, stage_models=tmp_path / "group")
        spy(live.models)
        frames = {n: list(session.frames(n, 0, int(sets.frame_index[n].data[0]) + 1))[-1] for n in names}  # frame set 0
        assert (cells.combine, cells.rule, cells.tta) == (proc.settings.stages.combine, proc.settings.stages.consensus, proc.settings.stages.tta)
        asked.clear()
        assert live.stage_consensus(frames) == cells.consensus_at(1, 0)
        assert set(asked) == {proc.settings.stages.tta}
        live.close()
    with pytest.raises(AsmcheckError, match="already exists and is not empty"):
        train_stage_models(tiny_sessions, tmp_path / "group", proc, mode="group", epochs=1, imgsz=64)
    with pytest.raises(AsmcheckError, match="need more than 1 session"):
        train_stage_models(tiny_sessions[:1], tmp_path / "x", proc)
    with pytest.raises(AsmcheckError, match=re.escape("does not match this training: mode 'group' (expected 'single'), imgsz 64 (expected 128)")):
        train_stage_models(tiny_sessions, tmp_path / "y", proc, mode="group", base_model=tmp_path / "group")  # a single model is the start
    with pytest.raises(AsmcheckError, match="use it with --mode group"):
        train_stage_models(tiny_sessions, tmp_path / "y", proc, mode="single", base_model=tmp_path / "group")
    with pytest.raises(AsmcheckError, match="use it with --mode group"):
        train_stage_models(tiny_sessions, tmp_path / "y", proc, mode="single", cell_images="all")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "manifest.json").write_text('{"mode": "single", "task": "classify", "imgsz": 128, "stages": 6, "roi": {"margin_m": 0.015, "height_m": 0.1}}')
    with pytest.raises(AsmcheckError, match="does not describe a single model's weights"):
        train_stage_models(tiny_sessions, tmp_path / "y", proc, mode="group", base_model=broken)
    assert not (tmp_path / "y").exists()


@pytest.mark.slow
def test_cells_start_from_the_base_models_weights() -> None:
    from types import SimpleNamespace

    import torch
    from ultralytics.nn.tasks import ClassificationModel

    from analysis.stages.ultralytics_env import start_from

    base = ClassificationModel("yolov8n-cls.yaml", nc=6, verbose=False)
    cell = ClassificationModel("yolov8n-cls.yaml", nc=3, verbose=False)
    ema = ClassificationModel("yolov8n-cls.yaml", nc=3, verbose=False)
    cell.names = ema.names = {0: "stage3", 1: "stage4", 2: "stage5"}  # ultralytics names the classes after the dataset's folders
    start_from(base.state_dict(), [1, 2, 3, 4, 5, 6])(SimpleNamespace(model=cell, ema=SimpleNamespace(ema=ema)))
    b, c, e = base.state_dict(), cell.state_dict(), ema.state_dict()
    same = [k for k in c if c[k].shape == b[k].shape]
    assert len(same) == len(c) - 2  # all but the class layer's weight and bias
    assert all(torch.equal(c[k], b[k]) and torch.equal(e[k], b[k]) for k in same)
    for k in ("model.9.linear.weight", "model.9.linear.bias"):  # the class layer: the base's rows of stages 3, 4, 5
        assert torch.equal(c[k], b[k][2:5]) and torch.equal(e[k], b[k][2:5])
    x = torch.rand(4, 3, 64, 64)
    base.eval(), cell.eval()
    with torch.no_grad():  # so the cell starts as the base model restricted to its stages
        torch.testing.assert_close(cell(x)[0].argmax(1), base(x)[0][:, 2:5].argmax(1))


def test_consensus_and_state_machine() -> None:
    from analysis.stages.timeline import consensus, run_state_machine

    pred = np.ma.array([[1, 2, 2, 2], [1, 2, 3, 2], [1, 2, 2, 2]], mask=[[0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0]])
    assert consensus(pred, "all").tolist() == [1, 2, None, None]
    assert consensus(pred, "majority").tolist() == [1, 2, 2, 2]
    seq = np.ma.array([1] * 5 + [2] * 12 + [1] * 3 + [2] * 10 + [3] * 9 + [1] * 20)
    tl = run_state_machine(sequence_lookup(seq), len(seq), 10, "group")
    # 12 x stage 2 moves forward; 3 x 1 and 9 x 3 are too short; the final 20 x 1 move back (rework)
    assert [(t["from"], t["to"], t["set_index"], t["confirmed_index"]) for t in tl.transitions] == [(1, 2, 5, 14), (2, 1, 39, 48)]
    assert tl.active[4] == 1 and tl.active[5] == 2 and tl.active[38] == 2 and tl.active[39] == 1  # dated from each run's start
    tl = run_state_machine(sequence_lookup(seq), len(seq), 3, "group")
    assert [(t["from"], t["to"]) for t in tl.transitions] == [(1, 2), (2, 1), (1, 2), (2, 3)]  # 3 -> 1 is no neighbour: ignored
    assert tl.transitions[1]["kind"] == "backward (rework)"
    single = run_state_machine(sequence_lookup(seq), len(seq), 3, "single")
    assert [(t["from"], t["to"]) for t in single.transitions] == [(1, 2), (2, 1), (1, 2), (2, 3), (3, 1)]


def test_the_mean_consensus_lets_a_confident_view_outweigh_two_hesitant_ones() -> None:
    from analysis.stages.inference import views_consensus

    # active stage 2 of a group (cells 1, 2, 3); three views at two frame sets
    p = np.zeros((3, 2, 6))
    p[:, 0, [1, 2]] = [[0.45, 0.55], [0.45, 0.55], [1.0, 0.0]]  # two views hardly see part 3, one clearly does not
    p[:, 1, [1, 2]] = [[0.2, 0.8], [0.3, 0.7], [0.6, 0.4]]  # two see it, one hesitates
    probs = {1: p, 2: p, 3: p}
    have = np.ones((3, 2), bool)
    assert views_consensus(2, probs, have, "majority", "neighbours").tolist() == [3, 3]
    assert views_consensus(2, probs, have, "mean", "neighbours").tolist() == [2, 3]  # frame set 0: p(3) 0.37 in the mean
    assert views_consensus(2, probs, have, "all", "neighbours").tolist() == [None, None]
    have[2] = False  # without the third view both agree
    assert views_consensus(2, probs, have, "mean", "neighbours").tolist() == [3, 3]
    assert views_consensus(2, probs, np.zeros((3, 2), bool), "mean", "neighbours").tolist() == [None, None]
    assert views_consensus(0, {0: p}, np.ones((3, 2), bool), "mean", "active").tolist() == [2, 3]  # a single model: its mean's best stage
    with pytest.raises(ValueError, match=r"have: expected shape \(V, n\)"):
        views_consensus(2, probs, np.ones(3, bool), "mean", "neighbours")


def test_a_tolerated_frame_set_neither_breaks_nor_counts() -> None:
    from analysis.stages.timeline import run_state_machine

    one = np.ma.array([1] * 5 + [2] * 6 + [0] + [2] * 4 + [1] * 3, mask=[False] * 11 + [True] + [False] * 7)  # one frame set without consensus
    central = np.ma.array([1] * 5 + [2] * 6 + [1] + [2] * 4 + [1] * 3)  # one of the active stage
    two = np.ma.array([1] * 5 + [2] * 6 + [1, 3] + [2] * 10 + [1] * 3)  # two in a row (3 is no neighbour of 1)
    for seq in (one, central):
        assert run_state_machine(sequence_lookup(seq), len(seq), 10, "group").transitions == []  # the thesis: the run restarts
        tl = run_state_machine(sequence_lookup(seq), len(seq), 10, "group", tolerance=1)
        assert [(t["from"], t["to"], t["set_index"], t["confirmed_index"]) for t in tl.transitions] == [(1, 2, 5, 15)]  # 10 counted, dated at the run's start
        assert tl.active[4] == 1 and tl.active[5:16].tolist() == [2] * 11
        assert run_state_machine(sequence_lookup(seq), len(seq), 11, "group", tolerance=1).transitions == []  # the tolerated one did not count
    tl = run_state_machine(sequence_lookup(two), len(two), 10, "group", tolerance=1)
    assert [(t["set_index"], t["confirmed_index"]) for t in tl.transitions] == [(13, 22)]  # broken by two in a row: the later run alone
    tl = run_state_machine(sequence_lookup(two), len(two), 10, "group", tolerance=2)
    assert [(t["set_index"], t["confirmed_index"]) for t in tl.transitions] == [(5, 16)]


def test_training_defaults_depend_on_the_mode() -> None:
    from analysis.stages.training import training_defaults

    assert training_defaults("group", None, None) == (8, "all")
    assert training_defaults("group", 12, "neighbours") == (12, "neighbours")
    assert training_defaults("single", None, None) == (10, None)
    with pytest.raises(AsmcheckError, match="use it with --mode group"):
        training_defaults("single", None, "neighbours")
    with pytest.raises(AsmcheckError, match="--cell-images 'some'"):
        training_defaults("group", None, "some")


def test_neighbour_vote_asks_the_two_cells_that_know_both_stages() -> None:
    from analysis.stages.inference import neighbour_vote

    def probs(**by_stage: float) -> np.ndarray:
        p = np.zeros(6)
        for name, value in by_stage.items():
            p[int(name[1:]) - 1] = value
        return p

    # active stage 3: cells 2 (stages 1-3), 3 (2-4), 4 (3-5)
    cell2, cell4 = probs(s1=0.0, s2=0.1, s3=0.9), probs(s3=0.3, s4=0.6, s5=0.1)
    stage, p = neighbour_vote(3, {2: cell2, 3: probs(s2=0.1, s3=0.3, s4=0.6), 4: cell4})
    assert stage == 4 and p == pytest.approx(0.65)  # part 4 placed: (0.6 + 0.7) / 2
    # cell 3 alone would say 4, but cell 4, which knows 3 and 4 as well, says 3: stays 3
    stage, p = neighbour_vote(3, {2: cell2, 3: probs(s2=0.1, s3=0.35, s4=0.55), 4: probs(s3=0.9, s4=0.1)})
    assert stage == 3 and p == pytest.approx(1 - 0.325)
    # cell 2 cannot tell 3 from 4 (it knows no 4): it has no say on the way forward, only on the way back
    stage, p = neighbour_vote(3, {2: probs(s2=0.9, s3=0.1), 3: probs(s2=0.05, s3=0.95), 4: cell4})
    assert stage == 3 and p == pytest.approx(1 - 0.475)  # back (0.9 + 0.05) / 2, forward (0 + 0.7) / 2
    stage, p = neighbour_vote(3, {2: probs(s2=0.9, s3=0.1), 3: probs(s2=0.3, s3=0.7), 4: cell4})
    assert stage == 2 and p == pytest.approx(0.6)  # back (0.9 + 0.3) / 2
    # the end cells have one neighbour; batches of views keep their shape
    stage, _ = neighbour_vote(1, {1: np.stack([probs(s1=0.2, s2=0.8), probs(s1=0.9, s2=0.1)]), 2: np.stack([probs(s1=0.3, s2=0.6, s3=0.1)] * 2)})
    assert stage.tolist() == [2, 1]  # forward (0.8 + 0.7) / 2 and (0.1 + 0.7) / 2
    assert neighbour_vote(6, {5: probs(s5=0.3, s6=0.7), 6: probs(s5=0.2, s6=0.8)})[0] == 6
    assert neighbour_vote(6, {5: probs(s4=0.5, s5=0.3, s6=0.2), 6: probs(s5=0.6, s6=0.4)})[0] == 5  # back (0.8 + 0.6) / 2
    with pytest.raises(ValueError, match="the active cell 3"):
        neighbour_vote(3, {2: cell2, 4: cell4})


def vote_evidence(per_view: np.ma.MaskedArray):
    """Evidence for :func:`redate_onsets` from the views' votes: ``per_view`` is the ``(V, T)`` stage each view gave at
    each frame set as read for the stage then active (masked: no image); a vote for ``a`` weighs 1
    for ``a``, one for ``b`` 1 for ``b``, any other 0 for both."""
    per_view = np.ma.asarray(per_view)
    data, have = np.ma.getdata(per_view), ~np.ma.getmaskarray(per_view)

    def evidence(a: int, b: int, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        return have[:, lo:hi] & (data[:, lo:hi] == a), have[:, lo:hi] & (data[:, lo:hi] == b)

    return evidence


def test_onsets_are_dated_at_the_change_point_of_the_votes() -> None:
    from analysis.stages.timeline import consensus, redate_onsets, run_state_machine

    # three views; stage 2 from frame set 20, but one view lags and at 23-24 two views flicker back to 1
    votes = np.ones((3, 60), np.int64)
    votes[:, 20:] = 2
    votes[1, 20:26] = 1
    votes[0, 23:25] = 1
    per_view = np.ma.array(votes)
    tl = run_state_machine(sequence_lookup(consensus(per_view, "majority")), 60, 10, "group")
    assert [(t["set_index"], t["confirmed_index"]) for t in tl.transitions] == [(25, 34)]  # the stable run starts after the flicker
    fit = redate_onsets(tl, vote_evidence(per_view))
    assert [(t["set_index"], t["run_index"], t["confirmed_index"]) for t in fit.transitions] == [(20, 25, 34)]
    assert fit.active[:20].tolist() == [1] * 20 and fit.active[20:].tolist() == [2] * 40
    # frame sets without any image between the stages: the middle of the gap
    gap = np.ma.array(votes.copy(), mask=np.zeros_like(votes, bool))
    gap[:, 20:26] = 2
    gap[:, 14:20] = np.ma.masked
    tl = run_state_machine(sequence_lookup(consensus(gap, "majority")), 60, 10, "group")
    assert redate_onsets(tl, vote_evidence(gap)).transitions[0]["set_index"] == 17  # every onset from 14 to 20 fits the votes as well: the middle
    # over random votes the fitted onset is never after the stable run's start, and rework is dated the same way
    rng = np.random.default_rng(0)
    truth = np.repeat([1, 2, 3, 2, 3, 4], 30)
    noisy = np.where(rng.random((3, truth.size)) < 0.25, truth + rng.choice([-1, 1], (3, truth.size)), truth)
    per_view = np.ma.array(noisy)
    tl = run_state_machine(sequence_lookup(consensus(per_view, "majority")), truth.size, 5, "single")
    fit = redate_onsets(tl, vote_evidence(per_view))
    assert [t["to"] for t in tl.transitions] == [2, 3, 2, 3, 4]
    assert all(f["set_index"] <= t["set_index"] for f, t in zip(fit.transitions, tl.transitions, strict=True))
    changes = np.array([30, 60, 90, 120, 150])
    assert np.abs([t["set_index"] for t in fit.transitions] - changes).max() <= 2  # the stable runs start up to 10 late (160 for 150)
    assert np.mean(fit.active == truth) >= np.mean(np.asarray(tl.active) == truth)
    with pytest.raises(ValueError, match=r"old: expected shape \(V, 38\), got \(3, 37\)"):
        redate_onsets(tl, lambda a, b, lo, hi: vote_evidence(per_view)(a, b, lo, hi - 1))


class _TableModels:
    """Stands in for :class:`StageModels` in :class:`analysis.stages.inference.LazyCells`: ``scores`` looks the
    per-stage probabilities up in a table; an input image is its ``(view, frame set)`` index, so it
    has no mirror image (``settings.stages.tta = "none"``)."""

    def __init__(self, mode: str, table: dict[int, np.ndarray]) -> None:
        self.mode, self.n_stages, self.table, self.models = mode, table[min(table)].shape[-1], table, dict.fromkeys(table)

    def scores(self, cell: int, images: np.ndarray, tta: str) -> np.ndarray:
        if tta != "none":
            raise ValueError(f"tta: a table has no mirror images, got {tta!r}")
        return self.table[cell][images[:, 0], images[:, 1]]


def test_soft_onsets_weigh_the_views_probabilities() -> None:
    from analysis.stages.inference import infer, toward
    from recorder.config import StageSettings

    # one model, three views; stage 1 (at 14-15 with 0.3 for stage 3), at 16-19 every view's best guess
    # is 3 (neither 1 nor 2, 0.9), then stage 2
    p = np.zeros((3, 50, 6))
    p[:, :14, 0] = 1.0
    p[:, 14:16, [0, 2]] = [0.7, 0.3]
    p[:, 16:20, [0, 2]] = [0.1, 0.9]
    p[:, 20:, 1] = 1.0
    T = p.shape[1]
    index = np.stack(np.broadcast_arrays(np.arange(3)[:, None], np.arange(T)[None, :]), axis=-1)  # (V, T, 2)
    onsets = {}
    for onset in ("soft", "fit", "run"):
        settings = dataclasses.replace(StageSettings(), onset=onset, tolerance=0, tta="none")
        tl, _ = infer(_TableModels("single", {0: p}), index, np.ones((3, T), bool), np.arange(T), T, settings)
        assert [(t["from"], t["to"], t["confirmed_index"]) for t in tl.transitions] == [(1, 2, 29)]
        onsets[onset] = tl.transitions[0]["set_index"]
    # the votes fit every onset from 16 to 20 equally (none for 1 or 2), their middle is 18; the
    # probabilities of a stage beyond 1 (0.3, then 0.9) place the change at 16
    assert onsets == {"soft": 16, "fit": 18, "run": 20}
    assert toward(1, True, {0: p[0, 15]}) == pytest.approx(0.3) and toward(3, False, {0: p[0, 15]}) == pytest.approx(0.7)
    # a group: the mean over the two cells that know both stages of the question
    cells = {2: np.eye(6)[[1]] * 0.6 + np.eye(6)[[2]] * 0.4, 3: np.eye(6)[[2]] * 0.2 + np.eye(6)[[3]] * 0.8, 4: np.eye(6)[[3]] * 0.5 + np.eye(6)[[2]] * 0.5}
    assert toward(3, True, cells)[0] == pytest.approx((0.8 + 0.5) / 2) and toward(3, False, cells)[0] == pytest.approx((0.6 + 0.0) / 2)
    with pytest.raises(ValueError, match="cell 3 or 4"):
        toward(3, True, {1: cells[2], 2: cells[2]})


def test_frame_sets_between_samples_take_the_nearest() -> None:
    from analysis.stages.timeline import nearest_sample

    chosen = np.arange(0, 11, 3)  # the models ran on 0, 3, 6, 9
    assert chosen[nearest_sample(chosen, 11)].tolist() == [0, 0, 3, 3, 3, 6, 6, 6, 9, 9, 9]
    assert nearest_sample(np.arange(0, 9, 2), 9).tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4]  # a tie goes to the earlier sample
    frames = np.array([1] * 7 + [2] * 13)  # the stage changes at frame set 7, between the samples at 6 and 9
    chosen = np.arange(0, 20, 3)
    held = frames[chosen][nearest_sample(chosen, 20)]
    assert np.flatnonzero(np.diff(held))[0] + 1 == 8  # dated one frame set late, not two (the last sample held on: 9)
    with pytest.raises(ValueError, match=r"expected shape \(J,\) with J >= 1, got \(0,\)"):
        nearest_sample(np.array([], int), 4)


@pytest.mark.slow
def test_stages_step_and_eval_run(tiny_sessions, tmp_path: Path) -> None:
    import torch

    from analysis.pipeline.runner import STEPS, run_pipeline
    from analysis.stages.evaluation import evaluate_session, summarise
    from analysis.stages.step import read_stages

    proc = load_procedure()
    train_stage_models(tiny_sessions, tmp_path / "single", proc, mode="single", epochs=1, imgsz=64, stride=2, batch=16)
    steps = [s for s in STEPS if s.name in ("sync", "stages")]
    out = run_pipeline(tiny_sessions[1], steps=steps, overrides=[f'settings.stages.models="{tmp_path / "single"}"'])
    assert [o.status for o in out] == ["ran", "ran"]
    table = read_stages(tiny_sessions[1] / "analysis" / "stages.parquet")
    assert {"pred.kinect", "conf.left", "consensus", "active"} <= set(table)
    ev = evaluate_session(StageModels(tmp_path / "single"), tiny_sessions[1], proc, proc.settings.stages)
    np.testing.assert_array_equal(table["active"], ev.active)  # the step (lazy, active cell only) and the evaluation agree
    s = summarise([ev], 6)
    assert 0.0 <= s["timeline_accuracy"] <= 1.0 and np.array(s["confusion"]).sum() > 0
    cmd = [sys.executable, "-m", "asmcheck", "eval", "stages", "--models", str(tmp_path / "single"), "--sessions", str(tiny_sessions[1])]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=600)
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    assert out[-1] == f"timeline accuracy: {s['timeline_accuracy']:.3f}" and any(line.startswith("  accuracy per view  kinect ") for line in out)
    other = train_stage_models(tiny_sessions, tmp_path / "seed1", proc, mode="single", epochs=1, imgsz=64, stride=2, batch=16, seed=1)
    assert other["seed"] == 1 and json.loads((tmp_path / "single" / "manifest.json").read_text())["seed"] == 0
    a, b = (torch.load(tmp_path / d / "model_0.pt", weights_only=True) for d in ("single", "seed1"))
    assert any(not torch.equal(a[k], b[k]) for k in a)  # the seed reaches ultralytics (initialisation, batch order)


@pytest.mark.slow
def test_tiny_detection_model_trains_and_predicts(tiny_sessions, tmp_path: Path) -> None:
    from analysis.stages.datasets import letterbox
    from analysis.stages.evaluation import evaluate_session, summarise
    from recorder.session import open_session

    proc = load_procedure()
    samples = session_samples(tiny_sessions[0], 1, 6)
    assert any(s.box is not None for s in samples)  # the simulator's workpiece boxes
    manifest = train_stage_models(tiny_sessions, tmp_path / "det", proc, mode="single", epochs=1, imgsz=64, stride=2, batch=8, task="detect")
    assert manifest["task"] == "detect" and manifest["base"] == "yolov8s.yaml" and "val_map50" in manifest["cells"]["0"]
    models = StageModels(tmp_path / "det")
    session = open_session(tiny_sessions[1])
    frame = next(session.frames("kinect"))
    x = models.prepare(frame, session.rig()["kinect"], proc)
    assert x.shape == (64, 64, 3) and np.array_equal(x, letterbox(frame, 64))
    stage, conf = models.predict(0, np.stack([x, x]), "flip")  # a detector's frame and its mirror image
    np.testing.assert_allclose(models.scores(0, np.stack([x]), "flip").sum(axis=1), 1.0, atol=1e-6)
    assert stage.shape == (2,) and set(stage) <= {1, 2, 3, 4, 5, 6} and np.all((conf >= 0) & (conf <= 1))
    s = summarise([evaluate_session(models, tiny_sessions[1], proc, proc.settings.stages)], 6)
    assert np.array(s["confusion"]).sum() > 0
    with pytest.raises(AsmcheckError, match="--task"):
        train_stage_models(tiny_sessions, tmp_path / "x", proc, task="segment")
    with pytest.raises(AsmcheckError, match="--sampling 'sparse'"):
        train_stage_models(tiny_sessions, tmp_path / "x", proc, sampling="sparse")
    assert not (tmp_path / "x").exists()  # refused before anything is written


@pytest.mark.slow
def test_labels_from_an_engineers_csv(tiny_sessions, tmp_path: Path) -> None:
    import shutil

    session = tmp_path / "labelled"
    shutil.copytree(tiny_sessions[0], session, ignore=shutil.ignore_patterns(TRUTH_DIR, "analysis"))
    with pytest.raises(AsmcheckError, match="has no stage labels"):
        session_samples(session, 1, 6)
    (session / LABELS_FILE).write_text("start_s,end_s,stage\n0,2.0,1\n2.0,4.0,2\n", encoding="utf-8")
    samples = session_samples(session, 1, 6)
    assert {s.stage for s in samples} == {1, 2}
    from recorder.session import open_session

    sess = open_session(session)
    t0 = min(sess.timestamps(n).host_time_ns[0] for n in sess.streams)
    t_s = (sess.timestamps("kinect").host_time_ns - t0) / 1e9
    kinect = {s.frame: s.stage for s in samples if s.view == "kinect"}
    assert kinect == {i: 1 if t < 2.0 else 2 for i, t in enumerate(t_s) if t < 4.0}  # frames outside every range are left out
    for text, message in [
        ("start,end,stage\n", "expected the header"),
        ("start_s,end_s,stage\n0,1,9\n", "stage 9 is not one of"),
        ("start_s,end_s,stage\n0,2,1\n1,3,2\n", "overlap"),
        ("start_s,end_s,stage\n0,x,1\n", "row 2"),
    ]:
        (session / LABELS_FILE).write_text(text, encoding="utf-8")
        with pytest.raises(AsmcheckError, match=message):
            session_samples(session, 1, 6)


def test_actions_from_transitions_and_the_hand() -> None:
    from analysis.verdict.actions import in_area, segment_actions

    proc = load_procedure()
    T = 200
    time_ns = np.arange(T) * 33_333_333
    palm = np.full((T, 3), np.nan)
    area2 = np.array(proc.area(2).center_m) - [0.0, 0.0, 0.08]  # 8 cm above bin 2
    palm[60:70] = area2
    assert in_area(palm[60:61], proc.area(2)).all() and not in_area(palm[:1], proc.area(2)).any()
    transitions = [
        {"set_index": 50, "from": 1, "to": 2},
        {"set_index": 90, "from": 2, "to": 3},
        {"set_index": 120, "from": 3, "to": 2},  # rework: the part is taken out again
        {"set_index": 150, "from": 2, "to": 3},
    ]
    result = segment_actions(proc, transitions, palm, time_ns)
    acts = result["actions"]
    assert [(a["action"], a["start_set"], a["end_set"]) for a in acts] == [(1, 0, 50), (2, 60, 90), (2, 120, 150)]
    assert acts[1]["start_from"] == "hand entered area 2" and acts[0]["start_from"] == "end of previous action"
    assert acts[2]["flags"] == ["repeated"]
    assert result["missing"] == [3, 4, 5]
    assert any("went back 3 -> 2" in f for f in result["flags"]) and any("action 5 never completed" in f for f in result["flags"])


def test_summary_per_view_and_by_transition() -> None:
    from analysis.stages.evaluation import SessionEval, eval_lines, summarise

    truth = np.array([1] * 10 + [2] * 10 + [3] * 10)
    per_view = np.stack([truth, np.where(np.arange(30) < 12, 1, truth), np.full(30, 2)])  # right, 2 frames late, stuck at 2
    active = np.array([1] * 12 + [2] * 18)  # 1->2 dated 2 late, 2->3 never
    transitions = [{"set_index": 12, "confirmed_index": 21, "from": 1, "to": 2, "kind": "forward"}]
    ev = SessionEval(truth, per_view, active, transitions, [(10, 2), (20, 3)], ["kinect", "left", "right"])
    s = summarise([ev, ev], 3)
    assert s["view_accuracy"] == pytest.approx({"kinect": 1.0, "left": 28 / 30, "right": 10 / 30})
    assert s["delays_by_transition"] == {"1->2": [2, 2], "2->3": [None, None]}
    assert s["missed_transitions"] == 2 and s["extra_transitions"] == 0 and s["timeline_accuracy"] == pytest.approx(18 / 30)
    lines = eval_lines("m", s)
    assert "  accuracy per view  kinect 1.000, left 0.933, right 0.333" in lines
    assert any(line.endswith("1->2: +2 +2; 2->3: - -") for line in lines)


def test_modes_compared_over_models_and_sessions() -> None:
    from analysis.stages.evaluation import SessionEval, compare_modes, comparison_lines, recall_and_adjacent, view_confusion

    truth = np.array([1] * 4 + [2] * 4 + [3] * 2)
    per_view = np.ma.array(np.stack([truth, np.where(np.arange(10) == 4, 1, truth)]), mask=np.zeros((2, 10), bool))
    per_view[1, 9] = np.ma.masked  # no image
    conf = view_confusion(SessionEval(truth, per_view, truth, [], [], ["a", "b"]), 3)
    np.testing.assert_array_equal(conf, [[8, 0, 0], [1, 7, 0], [0, 0, 3]])
    recall, adjacent = recall_and_adjacent(conf)
    assert recall == pytest.approx((1 + 7 / 8 + 1) / 3) and adjacent == pytest.approx(1 / 19)
    np.testing.assert_allclose(recall_and_adjacent(np.stack([conf, np.diag([2, 0, 2])]))[0], [recall, 1.0])  # a stage that never occurs is left out

    def model(errors: list[int]) -> np.ndarray:  # (sessions, 3, 3): 100 frames per stage, ``errors`` of stage 2 read as 1
        return np.stack([[[100, 0, 0], [e, 100 - e, 0], [0, 0, 100]] for e in errors])

    better = compare_modes([model([1, 2, 1, 2]), model([2, 1, 2, 1])], [model([10, 12, 11, 9])], draws=500)
    assert better.sessions == 4 and better.draws == 500 and better.group_recall.shape == (2,) and better.single_recall.shape == (1,)
    assert 0 < better.recall_interval[0] < better.recall_interval[1] and better.adjacent_interval[1] < 0
    lines = comparison_lines(better)
    assert lines[0] == "group against single (2 group and 1 single models, per view, each pooled over 4 sessions):"
    assert "group at least as good in 2 of 2 pairs" in lines[1] and "group at least as good in 2 of 2 pairs" in lines[2]
    # one single model as good as the group's best, one far worse: the mean favours the group, the pairs and the interval say how much
    mixed = compare_modes([model([3, 3, 3, 3])], [model([3, 3, 3, 3]), model([20, 20, 20, 20])], draws=500)
    assert "group at least as good in 2 of 2 pairs" in comparison_lines(mixed)[1]
    assert mixed.recall_interval[0] == pytest.approx(0.0) and mixed.recall_interval[1] > 0  # drawing the good single model twice ties
    with pytest.raises(ValueError, match="at least one model of each mode"):
        compare_modes([model([1])], [])
    with pytest.raises(ValueError, match=re.escape("confusion: expected shape (4, 3, 3), got (3, 3, 3)")):
        compare_modes([model([1, 2, 1, 2])], [model([1, 2, 1])])
