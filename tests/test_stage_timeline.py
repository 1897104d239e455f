"""The stage timeline: consensus of the views, the stability state machine and its tolerance, onsets
dated at the change point of the votes, frame sets between samples."""

from __future__ import annotations

import numpy as np
import pytest


def sequence_lookup(seq: np.ma.MaskedArray):
    """``consensus_at(k, t)`` for :func:`analysis.stages.timeline.run_state_machine` over one precomputed ``(T,)`` consensus."""
    return lambda k, t: None if np.ma.getmaskarray(seq)[t] else int(np.ma.getdata(seq)[t])


def vote_evidence(per_view: np.ma.MaskedArray):
    """Evidence for :func:`redate_onsets` from the views' votes: ``per_view`` is the ``(V, T)`` stage each view gave at
    each frame set as read for the stage then active (masked: no image); a vote for ``a`` weighs 1
    for ``a``, one for ``b`` 1 for ``b``, any other 0 for both."""
    per_view = np.ma.asarray(per_view)
    data, have = np.ma.getdata(per_view), ~np.ma.getmaskarray(per_view)

    def evidence(a: int, b: int, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        return have[:, lo:hi] & (data[:, lo:hi] == a), have[:, lo:hi] & (data[:, lo:hi] == b)

    return evidence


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


def test_a_run_open_when_the_recording_ends_is_confirmed_there_once_long_enough() -> None:
    from analysis.stages.timeline import run_state_machine

    ends = np.ma.array([1] * 5 + [2] * 12 + [3] * 8)  # the recording stops 8 frame sets into stage 3
    tl = run_state_machine(sequence_lookup(ends), len(ends), 10, "single", tolerance=1, end_run=8)
    assert [(t["from"], t["to"], t["set_index"], t["confirmed_index"], t.get("at_end", False)) for t in tl.transitions] == [
        (1, 2, 5, 14, False),
        (2, 3, 17, 24, True),
    ]
    assert tl.active[16] == 2 and tl.active[17:].tolist() == [3] * 8  # dated from the run's start, as a full run
    for end_run in (9, None):  # too short, or no end rule (live): the open run is lost
        tl = run_state_machine(sequence_lookup(ends), len(ends), 10, "single", tolerance=1, end_run=end_run)
        assert [t["to"] for t in tl.transitions] == [2] and tl.active[-1] == 2
    missed = np.ma.array([1] * 5 + [3] * 9 + [0], mask=[False] * 14 + [True])  # the last frame set does not show it
    assert run_state_machine(sequence_lookup(missed), len(missed), 10, "single", tolerance=1, end_run=8).transitions == []
    group = np.ma.array([1] * 5 + [3] * 9)  # group mode: 3 is no neighbour of 1, at the end as during the recording
    assert run_state_machine(sequence_lookup(group), len(group), 10, "group", end_run=8).transitions == []
    with pytest.raises(ValueError, match=r"end_run: expected 1 to n_stable \(10\) frame sets, got 11"):
        run_state_machine(sequence_lookup(ends), len(ends), 10, "single", end_run=11)


def test_the_end_run_from_its_share_and_a_transition_confirmed_at_the_end_dated_by_the_votes() -> None:
    from analysis.stages.timeline import consensus, min_end_run, redate_onsets, run_state_machine

    assert [min_end_run(share, 10) for share in (0.05, 0.7, 0.8, 1.0)] == [1, 7, 8, 10]  # 1.0: a full run, never confirmed at the end
    with pytest.raises(ValueError, match=r"share: expected a number in \(0, 1\], got 0"):
        min_end_run(0, 10)
    votes = np.ones((3, 40), np.int64)
    votes[:, 31:] = 2  # the recording ends 9 frame sets into stage 2; at 33-34 two views flicker back to 1
    votes[1:, 33:35] = 1
    per_view = np.ma.array(votes)
    tl = run_state_machine(sequence_lookup(consensus(per_view, "majority")), 40, 10, "single", end_run=min_end_run(0.5, 10))
    fit = redate_onsets(tl, vote_evidence(per_view))  # the run after the flicker, confirmed at the end, dated at the change
    assert [(t["set_index"], t["run_index"], t["confirmed_index"], t["at_end"]) for t in fit.transitions] == [(31, 35, 39, True)]
    assert fit.active[:31].tolist() == [1] * 31 and fit.active[31:].tolist() == [2] * 9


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
