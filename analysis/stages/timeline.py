"""The stage timeline of a session from the consensus of its views (thesis 3.2.4).

The *consensus* of a frame set is the stage all views agree on (or a majority of them,
:func:`consensus`). The active stage moves to a new stage after ``n_stable`` frame sets of that
consensus (:class:`StageFilter`; in ``group`` mode only to a neighbouring stage: forward, or
backward for rework), a run surviving up to ``tolerance`` frame sets in a row that do not show its
stage (:func:`run_state_machine`). Offline, a run still open when the recording ends is confirmed
there once it has shown its stage in :func:`min_end_run` frame sets (:meth:`StageFilter.close`), and each
confirmed transition is dated at the change point of the views' evidence for the new stage
(:func:`redate_onsets`), or at the first frame set of its stable run.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from recorder.arrays import check_shape


def consensus(pred: np.ndarray, rule: str) -> np.ma.MaskedArray:
    """``(V, T)`` per-view stages (masked = no prediction) -> ``(T,)`` consensus (masked = none).

    ``all``: every view that predicted agrees and all views predicted; ``majority``: more than
    half of the views agree (``mean`` needs the probabilities: :func:`analysis.stages.inference.views_consensus`).
    """
    if rule not in ("all", "majority"):
        raise ValueError(f"rule: expected all or majority, got {rule!r}")
    V, T = pred.shape
    data = np.ma.getdata(pred)
    have = ~np.ma.getmaskarray(pred)
    out = np.ma.masked_all(T, dtype=np.int64)
    for s in np.unique(data[have]):
        votes = np.sum(have & (data == s), axis=0)
        ok = votes == V if rule == "all" else votes * 2 > V
        out[ok] = s
    return out


@dataclass
class StageTimeline:
    """The state machine's result per frame set."""

    active: np.ndarray  # (T,) the active stage after each frame set
    used: np.ndarray  # (T,) the stage (group cell) whose consensus was read at each frame set
    consensus: np.ma.MaskedArray  # (T,) the consensus that was read
    transitions: list[dict] = field(default_factory=list)


@dataclass
class StageFilter:
    """The stability filter and sliding rule, one consensus at a time (offline and live share it).

    Only a consensus different from the active stage counts; in group mode a cell knows only
    k - 1 and k + 1. After ``n_stable`` frame sets of the same such consensus the active stage
    becomes it. A run survives up to ``tolerance`` frame sets in a row that do not show its stage
    (no consensus, the active stage, or another one); they are not counted. ``tolerance = 0`` is
    the thesis's run of consecutive frame sets.
    """

    n_stable: int
    mode: str
    tolerance: int = 0
    state: int = 1
    _run_stage: int | None = None
    _run: int = 0  # frame sets of the run that showed its stage
    _span: int = 0  # frame sets since the run's first one, its first and the tolerated ones included
    _miss: int = 0  # tolerated frame sets in a row, just now

    def step(self, c: int | None) -> tuple[int, int, int] | None:
        """Feed the consensus of one frame set (``None``: none); on a confirmed transition return
        ``(from, to, span)``, ``span`` the frame sets from the run's first one to this one."""
        counts = c is not None and c != self.state and (self.mode != "group" or abs(c - self.state) == 1)
        if counts and c == self._run_stage:
            self._run, self._span, self._miss = self._run + 1, self._span + 1, 0
        elif self._run_stage is not None and self._miss < self.tolerance:
            self._span, self._miss = self._span + 1, self._miss + 1
            return None
        elif counts:
            self._run_stage, self._run, self._span, self._miss = c, 1, 1, 0
        else:
            self._run_stage, self._run, self._span, self._miss = None, 0, 0, 0
            return None
        if self._run < self.n_stable:
            return None
        return self._confirm()

    def close(self, end_run: int) -> tuple[int, int, int] | None:
        """The recording has ended: confirm the open run, as :meth:`step` would, if it showed its stage
        in at least ``end_run`` frame sets (``<= n_stable``), the last frame set included; else ``None``.
        A recording stopped within ``n_stable`` frame sets of a stage change no longer loses it."""
        if self._run_stage is None or self._miss or self._run < end_run:
            return None
        return self._confirm()

    def _confirm(self) -> tuple[int, int, int]:
        out = (self.state, self._run_stage, self._span)
        self.state, self._run_stage, self._run, self._span, self._miss = self._run_stage, None, 0, 0, 0
        return out


#: what a transition confirmed at the recording's end (``"at_end": True``) is said with, in the terminal and the verdict's reasons
AT_END = " (confirmed at the recording's end)"


def min_end_run(share: float, n_stable: int) -> int:
    """The frame sets a run still open when the recording ends must have shown its stage to be
    confirmed there: ``ceil(share * n_stable)`` (``share`` in (0, 1]; 1: ``n_stable``, a full run only)."""
    if not 0 < share <= 1:
        raise ValueError(f"share: expected a number in (0, 1], got {share}")
    return max(1, math.ceil(share * n_stable - 1e-9))  # 0.7 * 10 is 7.000000000000001 in floating point


def run_state_machine(
    consensus_at: Callable[[int, int], int | None], T: int, n_stable: int, mode: str, tolerance: int = 0, end_run: int | None = None
) -> StageTimeline:
    """Apply the stability filter and the sliding rule (:class:`StageFilter`) over ``T`` frame sets.

    ``consensus_at(k, t)`` is the consensus of the model for active stage ``k`` at frame set ``t``
    (``None``: no consensus; the same model for every ``k`` in single mode), asked for in time
    order, so a caller can compute it lazily: only the active cell's model runs. A transition is
    *confirmed* at the ``n_stable``-th frame set of the run that shows its stage (``confirmed_index``:
    what a live view can know) and dated from the run's first frame set (``set_index``: the active
    timeline changes there). ``tolerance``: see :class:`StageFilter`. ``end_run``: a run still open
    after the last frame set is confirmed there (``"at_end": True``) if it showed its stage in that many
    frame sets (:meth:`StageFilter.close`); ``None``: only full runs count, as live.
    """
    if end_run is not None and not 1 <= end_run <= n_stable:
        raise ValueError(f"end_run: expected 1 to n_stable ({n_stable}) frame sets, got {end_run}")
    active = np.empty(T, np.int64)
    used = np.empty(T, np.int64)
    cons = np.ma.masked_all(T, dtype=np.int64)
    filt = StageFilter(n_stable, mode, tolerance)
    transitions = []

    def confirmed(step: tuple[int, int, int], t: int, **extra) -> None:
        before, after, span = step
        onset = t - span + 1
        kind = "forward" if after > before else "backward (rework)"
        transitions.append({"set_index": onset, "confirmed_index": t, "from": before, "to": after, "kind": kind, **extra})
        active[onset : t + 1] = after  # offline, the new stage is dated from the first frame set of its stable run

    for t in range(T):  # a state machine: each frame set depends on the state the last one left
        used[t] = filt.state
        c = consensus_at(filt.state, t)
        if c is not None:
            cons[t] = c
        active[t] = filt.state
        step = filt.step(c)
        if step is not None:
            confirmed(step, t)
    if T and end_run is not None and (step := filt.close(end_run)) is not None:
        confirmed(step, T - 1, at_end=True)
    return StageTimeline(active, used, cons, transitions)


def nearest_sample(chosen: np.ndarray, T: int) -> np.ndarray:
    """``(T,)`` index into ``chosen`` (the sorted ``(J,)`` frame sets the models ran on, ``J >= 1``) of
    the one nearest to each of ``T`` frame sets; a tie goes to the earlier one."""
    chosen = check_shape("chosen", np.asarray(chosen), ("J",))
    if not len(chosen):
        raise ValueError(f"chosen: expected shape (J,) with J >= 1, got {chosen.shape}")
    t = np.arange(T)
    right = np.minimum(np.searchsorted(chosen, t), len(chosen) - 1)
    left = np.maximum(right - 1, 0)
    return np.where(np.abs(chosen[right] - t) < np.abs(t - chosen[left]), right, left)


Evidence = Callable[[int, int, int, int], tuple[np.ndarray, np.ndarray]]
"""``(a, b, lo, hi) -> (old, new)``: ``(V, hi - lo)`` weights of each view for stage ``a`` and for ``b``
at frame sets ``lo .. hi - 1`` (0 where a view has no image)."""


def redate_onsets(timeline: StageTimeline, evidence: Evidence) -> StageTimeline:
    """Date each transition at the change point of the views' evidence, offline.

    For the transition from ``a`` to ``b`` confirmed at ``c``, over the frame sets since the previous
    confirmation (``w0 .. c``), the onset ``s`` maximises the weight for ``a`` before ``s`` plus the
    weight for ``b`` from ``s`` on (a step fitted to the views;
    :meth:`analysis.stages.inference.LazyCells.evidence`: the views' probabilities); of a run of
    equally good onsets (frame sets with weight for neither) the middle one is taken. A flicker just after the change (a view or a
    frame set that still shows the old stage) then no longer dates the transition at the end of the
    flicker. ``run_index`` keeps the first frame set of the stable run (the earlier dating). The
    confirmation (``confirmed_index``) and what was read are unchanged.
    """
    T = len(timeline.active)
    active = np.full(T, timeline.active[0] if not timeline.transitions else timeline.transitions[0]["from"], np.int64)
    transitions, w0 = [], 0
    for tr in timeline.transitions:
        c, a, b = tr["confirmed_index"], tr["from"], tr["to"]
        for_a, for_b = (check_shape(name, np.asarray(x, float), ("V", c + 1 - w0)) for name, x in zip(("old", "new"), evidence(a, b, w0, c + 1), strict=True))
        old, new = check_shape("old", for_a, for_b.shape).sum(axis=0), for_b.sum(axis=0)  # (c + 1 - w0,): all views' weight
        score = np.concatenate([[0], np.cumsum(old)[:-1]]) + np.cumsum(new[::-1])[::-1]  # onset at w0 .. c: weight for a before it, for b from it on
        best = np.flatnonzero(np.isclose(score, score.max(), rtol=0, atol=1e-9))
        block = np.split(best, np.flatnonzero(np.diff(best) > 1) + 1)[-1]  # the latest run of equal maxima
        onset = w0 + int(block[(len(block) - 1) // 2])
        transitions.append({**tr, "set_index": onset, "run_index": tr["set_index"]})
        active[onset:] = b
        w0 = c + 1
    return StageTimeline(active, timeline.used, timeline.consensus, transitions)
