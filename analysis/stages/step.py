"""Stages step: the assembly stage at every frame set from all views (thesis 3.2.3-3.2.4).

Every view's fixture crop is classified; a *consensus* exists when all views agree (or a majority,
or the stage the views' mean probabilities give, by setting). In ``group`` mode the active stage k moves forward after ``n_stable`` frame sets of
consensus k+1, backward after as many of k-1 (rework, flagged), a run surviving up to
``tolerance`` frame sets in a row that do not show its stage; the end cells cover two stages. A
view's stage at active stage k is read from the active cell k alone (``fusion = "active"``, the
thesis) or from the vote of the cells that know both stages of each question
(``"neighbours"``: cells k and k+1 on whether part k+1 is placed, cells k-1 and k on whether part k
came out; :func:`neighbour_vote`). ``single`` mode uses one model over all stages with the same
stability filter. The models run on every ``every``-th frame set, batched; a frame set in between
takes the prediction of the nearest one that ran. Offline, each confirmed transition is dated at
the change point of the views' probabilities of the new stage or of their votes
(:func:`redate_onsets`), or at the first frame set of its stable run. Output
``analysis/stages.parquet`` (per-view class and probability, consensus, active stage) and
``analysis/stages.json`` (transitions).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from analysis.pipeline.context import StepContext
from analysis.pipeline.sync import OUTPUT as SYNC_OUTPUT
from analysis.pipeline.sync import read_frame_sets
from analysis.stages.models import StageModels
from recorder.arrays import check_shape

FUSIONS = ("active", "neighbours")
OUTPUT = "stages.parquet"
TRANSITIONS = "stages.json"


def consensus(pred: np.ndarray, rule: str) -> np.ma.MaskedArray:
    """``(V, T)`` per-view stages (masked = no prediction) -> ``(T,)`` consensus (masked = none).

    ``all``: every view that predicted agrees and all views predicted; ``majority``: more than
    half of the views agree (``mean`` needs the probabilities: :func:`views_consensus`).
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
        out = (self.state, c, self._span)
        self.state, self._run_stage, self._run, self._span, self._miss = c, None, 0, 0, 0
        return out


def run_state_machine(consensus_at: Callable[[int, int], int | None], T: int, n_stable: int, mode: str, tolerance: int = 0) -> StageTimeline:
    """Apply the stability filter and the sliding rule (:class:`StageFilter`) over ``T`` frame sets.

    ``consensus_at(k, t)`` is the consensus of the model for active stage ``k`` at frame set ``t``
    (``None``: no consensus; the same model for every ``k`` in single mode), asked for in time
    order, so a caller can compute it lazily: only the active cell's model runs. A transition is
    *confirmed* at the ``n_stable``-th frame set of the run that shows its stage (``confirmed_index``:
    what a live view can know) and dated from the run's first frame set (``set_index``: the active
    timeline changes there). ``tolerance``: see :class:`StageFilter`.
    """
    active = np.empty(T, np.int64)
    used = np.empty(T, np.int64)
    cons = np.ma.masked_all(T, dtype=np.int64)
    filt = StageFilter(n_stable, mode, tolerance)
    transitions = []
    for t in range(T):  # a state machine: each frame set depends on the state the last one left
        used[t] = filt.state
        c = consensus_at(filt.state, t)
        if c is not None:
            cons[t] = c
        step = filt.step(c)
        if step is not None:
            before, after, span = step
            onset = t - span + 1
            kind = "forward" if after > before else "backward (rework)"
            transitions.append({"set_index": onset, "confirmed_index": t, "from": before, "to": after, "kind": kind})
            active[onset:t] = after  # offline, the new stage is dated from the first frame set of its stable run
        active[t] = filt.state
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


def toward(k: int, forward: bool, probs: Mapping[int, np.ndarray]) -> np.ndarray:
    """``(...)`` probability that a view shows a stage beyond ``k`` (``forward``) or before it.

    ``probs[c]`` is cell ``c``'s ``(..., n_stages)`` per-stage probabilities (:meth:`StageModels.scores`).
    One cell (the active cell alone, or a single model): its own. Several: the mean over the cells
    that know both stages of the question, ``k`` and ``k + 1`` forward, ``k - 1`` and ``k`` backward,
    among those given (:func:`neighbour_vote`).
    """
    if len(probs) == 1:
        asked = list(probs.values())
    else:
        asked = [probs[c] for c in ((k, k + 1) if forward else (k - 1, k)) if c in probs]
        if not asked:
            raise ValueError(f"probs: expected cell {k} or {k + 1 if forward else k - 1} among the cells, got {sorted(probs)}")
    return np.mean([p[..., k:].sum(axis=-1) if forward else p[..., : k - 1].sum(axis=-1) for p in asked], axis=0)  # column s - 1 is stage s


def neighbour_vote(k: int, probs: Mapping[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A view's stage at active stage ``k`` from the group cells around it, and its probability.

    ``probs[c]`` is cell ``c``'s ``(..., n_stages)`` per-stage probabilities (:meth:`StageModels.scores`)
    for the cells present among ``k - 1, k, k + 1``; ``k`` must be present. Whether part ``k + 1`` is
    placed is asked of the two cells that know both stage ``k`` and ``k + 1`` (cells ``k`` and
    ``k + 1``): ``f``, the mean of their probabilities of a stage beyond ``k``; whether part ``k`` came
    out again, of cells ``k - 1`` and ``k``: ``b``, the mean of their probabilities of a stage before
    ``k``. The stage is ``k + 1`` where ``f > 1/2`` and ``f >= b``, else ``k - 1`` where ``b > 1/2``, else
    ``k``; its probability is ``f``, ``b`` or ``1 - max(f, b)``. An end cell has no neighbour on one
    side, and there its own probability (0) is used.
    """
    if k not in probs:
        raise ValueError(f"probs: expected the active cell {k} among the cells, got {sorted(probs)}")
    f, b = toward(k, True, probs), toward(k, False, probs)
    forward = (f > 0.5) & (f >= b)
    backward = ~forward & (b > 0.5)
    stage = np.where(forward, k + 1, np.where(backward, k - 1, k))
    return stage, np.where(forward, f, np.where(backward, b, 1.0 - np.maximum(f, b)))


def window_cells(models: StageModels, k: int, fusion: str) -> list[int]:
    """The cells whose predictions are read at active stage ``k`` (single: the one model)."""
    if models.mode == "single":
        return [min(models.models)]
    return [k] if fusion == "active" else [c for c in (k - 1, k, k + 1) if c in models.models]


def read_stage(k: int, probs: Mapping[int, np.ndarray], fusion: str) -> tuple[np.ndarray, np.ndarray]:
    """Stage ``(...)`` and probability ``(...)`` at active stage ``k`` from the ``(..., n_stages)``
    probabilities of :func:`window_cells` (``active`` or single: the one cell's most probable stage)."""
    if fusion == "active" or len(probs) == 1:
        (p,) = probs.values()
        best = p.argmax(axis=-1)
        return best + 1, np.take_along_axis(p, best[..., None], axis=-1)[..., 0]
    return neighbour_vote(k, probs)


def views_consensus(k: int, probs: Mapping[int, np.ndarray], have: np.ndarray, rule: str, fusion: str) -> np.ma.MaskedArray:
    """``(n,)`` consensus at active stage ``k`` (masked: none) from the cells' ``(V, n, n_stages)``
    per-view probabilities ``probs`` (:func:`window_cells`) and ``(V, n)`` presence ``have``.

    ``all`` and ``majority``: of the stages the views read (:func:`read_stage`, :func:`consensus`);
    ``mean``: the stage read from the views' mean probabilities, so one confident view outweighs
    two hesitant ones (masked where no view has an image).
    """
    have = check_shape("have", np.asarray(have, bool), ("V", "n"))
    if rule != "mean":
        stage, _ = read_stage(k, probs, fusion)
        return consensus(np.ma.array(stage, mask=~have), rule)
    n = have.sum(axis=0)
    mean = {c: np.where(have[..., None], p, 0.0).sum(axis=0) / np.maximum(n, 1)[:, None] for c, p in probs.items()}
    stage, _ = read_stage(k, mean, fusion)
    return np.ma.array(stage, mask=n == 0)


Evidence = Callable[[int, int, int, int], tuple[np.ndarray, np.ndarray]]
"""``(a, b, lo, hi) -> (old, new)``: ``(V, hi - lo)`` weights of each view for stage ``a`` and for ``b``
at frame sets ``lo .. hi - 1`` (0 where a view has no image)."""


def vote_evidence(per_view: np.ma.MaskedArray) -> Evidence:
    """:data:`Evidence` from the views' votes: ``per_view`` is the ``(V, T)`` stage each view gave at
    each frame set as read for the stage then active (masked: no image); a vote for ``a`` weighs 1
    for ``a``, one for ``b`` 1 for ``b``, any other 0 for both."""
    per_view = check_shape("per_view", per_view, ("V", "T"))
    data, have = np.ma.getdata(per_view), ~np.ma.getmaskarray(per_view)

    def evidence(a: int, b: int, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        return have[:, lo:hi] & (data[:, lo:hi] == a), have[:, lo:hi] & (data[:, lo:hi] == b)

    return evidence


def redate_onsets(timeline: StageTimeline, evidence: Evidence) -> StageTimeline:
    """Date each transition at the change point of the views' evidence, offline.

    For the transition from ``a`` to ``b`` confirmed at ``c``, over the frame sets since the previous
    confirmation (``w0 .. c``), the onset ``s`` maximises the weight for ``a`` before ``s`` plus the
    weight for ``b`` from ``s`` on (a step fitted to the views; :func:`vote_evidence`, or
    :meth:`LazyCells.evidence`: the views' probabilities); of a run of equally good onsets (frame sets
    with weight for neither) the middle one is taken. A flicker just after the change (a view or a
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


def prepare_views(ctx_session, procedure, models: StageModels, sets, every: int, progress: Callable[[int, int], None] | None = None):
    """Decode every view once: ``(V, J, S, S, 3)`` model inputs at the chosen frame sets ``(J,)``
    (every ``every``-th), ``(V, J)`` presence, and the view names."""
    session = ctx_session
    rig = session.rig()
    views = [n for n, i in session.streams.items() if i.spec.kind == "colour"]
    chosen = np.arange(0, len(sets), every)
    inputs = np.zeros((len(views), len(chosen), models.imgsz, models.imgsz, 3), np.uint8)
    have = np.zeros((len(views), len(chosen)), bool)
    for v, name in enumerate(views):
        camera = rig[session.streams[name].spec.camera]
        idx = sets.frame_index[name]
        want = {int(idx.data[t]): j for j, t in enumerate(chosen) if not np.ma.getmaskarray(idx)[t]}
        if want:
            for i, frame in enumerate(session.frames(name, 0, max(want) + 1)):
                j = want.get(i)
                if j is not None:
                    inputs[v, j] = models.prepare(frame, camera, procedure)
                    have[v, j] = True
        if progress is not None:
            progress(v + 1, len(views) + 1)
    return inputs, have, chosen, views


class LazyCells:
    """Per-view predictions of each cell, computed in batched chunks only where a cell is asked.

    Frame set ``t`` takes the prediction of the nearest chosen frame set (:func:`nearest_sample`).
    ``fusion`` (group only): ``active``, the active cell's own prediction (the thesis), or
    ``neighbours``, the vote of the cells around it (:func:`neighbour_vote`). ``tta``: each input
    read as it is (``none``) or also mirrored (``flip``; :meth:`StageModels.scores`, which checks it).
    """

    def __init__(
        self,
        models: StageModels,
        inputs: np.ndarray,
        have: np.ndarray,
        chosen: np.ndarray,
        T: int,
        rule: str,
        fusion: str = "active",
        chunk: int = 64,
        *,
        tta: str,
    ) -> None:
        if fusion not in FUSIONS:
            raise ValueError(f"fusion: expected one of {', '.join(FUSIONS)}, got {fusion!r}")
        self.models, self.inputs, self.have, self.rule, self.chunk = models, inputs, have, rule, chunk
        self.fusion, self.tta = fusion, tta
        V, J = have.shape
        self.col = nearest_sample(chosen, T) if len(chosen) else np.full(T, -1)  # (T,) chosen column used at t
        self.probs = {k: np.zeros((V, J, models.n_stages)) for k in models.models}
        self.done = {k: np.zeros(J, bool) for k in models.models}
        self.evaluated = 0  # view images run through a model

    def _compute(self, cell: int, j: int) -> None:
        cols = np.arange(j, min(j + self.chunk, self.have.shape[1]))
        cols = cols[~self.done[cell][cols]]
        for v in range(self.have.shape[0]):
            use = cols[self.have[v, cols]]
            if len(use):
                self.probs[cell][v, use] = self.models.scores(cell, self.inputs[v, use], self.tta)
                self.evaluated += len(use)
        self.done[cell][cols] = True

    def _window(self, k: int, cols: np.ndarray) -> dict[int, np.ndarray]:
        """The ``(V, n, n_stages)`` probabilities at ``cols`` of the cells read at active stage ``k``
        (:func:`window_cells`), computed where still missing."""
        cells = window_cells(self.models, k, self.fusion)
        for c in cells:
            for j in np.unique(cols[~self.done[c][cols]]):  # a chunk from the first missing column on, then the next still missing
                if not self.done[c][j]:
                    self._compute(c, int(j))
        return {c: self.probs[c][:, cols] for c in cells}

    def evidence(self, a: int, b: int, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        """:data:`Evidence` from the probabilities: each view's probability ``q`` of a stage on ``b``'s
        side of ``a`` (:func:`toward`, over the cells read at active stage ``a``) weighs for ``b``, and
        ``1 - q`` for ``a``, at frame sets ``lo .. hi - 1`` (``(V, hi - lo)``; 0 where no image)."""
        cols = self.col[lo:hi]
        q = toward(a, b > a, self._window(a, cols))
        have = self.have[:, cols]
        return np.where(have, 1.0 - q, 0.0), np.where(have, q, 0.0)

    def read(self, k: int, cols: np.ndarray) -> tuple[np.ma.MaskedArray, np.ndarray]:
        """``(V, n)`` per-view stage (masked: no image) and probability (NaN: no image) for active stage
        ``k`` (single: any) at the chosen columns ``cols`` ``(n,)``."""
        stage, conf = read_stage(k, self._window(k, cols), self.fusion)
        have = self.have[:, cols]
        return np.ma.array(stage, mask=~have), np.where(have, conf, np.nan)

    def views_over(self, stage_at: np.ndarray) -> tuple[np.ma.MaskedArray, np.ndarray]:
        """``(V, T)`` per-view stage and probability, each frame set ``t`` read for active stage
        ``stage_at[t]`` (``(T,)``; single: ignored)."""
        stage_at = check_shape("stage_at", np.asarray(stage_at), (len(self.col),))
        V, T = self.have.shape[0], len(self.col)
        stage, conf = np.ma.masked_all((V, T), np.int64), np.full((V, T), np.nan)
        ok = self.col >= 0
        keys = np.zeros(T, np.int64) if self.models.mode == "single" else stage_at
        for k in np.unique(keys[ok]):
            at = np.flatnonzero(ok & (keys == k))
            stage[:, at], conf[:, at] = self.read(int(k), self.col[at])
        return stage, conf

    def consensus_at(self, cell: int, t: int) -> int | None:
        j = self.col[t]
        if j < 0:
            return None
        cols = np.array([j])
        c = views_consensus(cell, self._window(cell, cols), self.have[:, cols], self.rule, self.fusion)
        return None if np.ma.getmaskarray(c)[0] else int(np.ma.getdata(c)[0])


def infer(models: StageModels, inputs: np.ndarray, have: np.ndarray, chosen: np.ndarray, T: int, settings) -> tuple[StageTimeline, LazyCells]:
    """The stage timeline: the active cell's model or its neighbours' vote (group) or the single
    model, consensus, stability filter, and (``settings.onset``: ``soft`` or ``fit``) :func:`redate_onsets`."""
    cells = LazyCells(models, inputs, have, chosen, T, settings.consensus, settings.fusion, tta=settings.tta)
    if models.mode == "single":
        timeline = run_state_machine(lambda k, t: cells.consensus_at(0, t), T, settings.n_stable, "single", settings.tolerance)
    else:
        timeline = run_state_machine(cells.consensus_at, T, settings.n_stable, "group", settings.tolerance)
    if settings.onset == "soft":
        timeline = redate_onsets(timeline, cells.evidence)
    elif settings.onset == "fit":
        timeline = redate_onsets(timeline, vote_evidence(cells.views_over(timeline.used)[0]))
    return timeline, cells


def run(ctx: StepContext) -> list[str]:
    """The pipeline step (see the module docstring)."""
    s = ctx.procedure.settings.stages
    models = StageModels(Path(s.models))
    sets = read_frame_sets(ctx.analysis_dir / SYNC_OUTPUT)
    T = len(sets)
    inputs, have, chosen, views = prepare_views(ctx.session, ctx.procedure, models, sets, s.every, ctx.progress)
    timeline, cells = infer(models, inputs, have, chosen, T, s)
    per_view, per_conf = cells.views_over(timeline.used)  # (V, T): what was read for the active stage
    cons = timeline.consensus
    for tr in timeline.transitions:
        tr["time_ns"] = int(sets.time_ns[tr["set_index"]])
        tr["confirmed_time_ns"] = int(sets.time_ns[tr["confirmed_index"]])
    cols = {"set_index": pa.array(np.arange(T)), "time_ns": pa.array(sets.time_ns)}
    for v, name in enumerate(views):
        cols[f"pred.{name}"] = pa.array(np.ma.getdata(per_view[v]), mask=np.ma.getmaskarray(per_view[v]))
        cols[f"conf.{name}"] = pa.array(per_conf[v])
    cols["consensus"] = pa.array(np.ma.getdata(cons), mask=np.ma.getmaskarray(cons))
    cols["active"] = pa.array(timeline.active)
    pq.write_table(pa.table(cols), ctx.output(OUTPUT))
    ctx.output(TRANSITIONS).write_text(json.dumps({"mode": models.mode, "transitions": timeline.transitions}, indent=2) + "\n", encoding="utf-8")
    ctx.progress(1, 1)
    lines = [f"{models.mode} models from {s.models}: consensus ({s.consensus}) at {100 * (~np.ma.getmaskarray(cons)).mean():.1f}% of frame sets"]
    lines.append("  transitions: " + (", ".join(f"{t['from']}->{t['to']} at set {t['set_index']}" for t in timeline.transitions) or "none"))
    return lines


def read_stages(path: Path) -> dict[str, np.ndarray]:
    """``stages.parquet`` as arrays."""
    t = pq.read_table(path)
    return {c: t.column(c).to_numpy(zero_copy_only=False) for c in t.column_names}
