"""A view's assembly stage from the stage models, and the stage timeline inferred from all views.

Every view's fixture crop is classified (:meth:`analysis.stages.models.StageModels.scores`). A view's
stage at active stage k is read from the active cell k alone (``combine = "active"``, the thesis)
or from the vote of the cells that know both stages of each question (``"neighbours"``: cells k
and k+1 on whether part k+1 is placed, cells k-1 and k on whether part k came out;
:func:`neighbour_vote`); the end cells cover two stages, a ``single`` model all of them. The
views' consensus is of their stages, or the stage their mean probabilities give, by setting
(:func:`views_consensus`). The models run on every ``every``-th frame set, batched, and only where
the state machine asks (:class:`LazyCells`); a frame set in between takes the prediction of the
nearest one that ran. :func:`infer` puts it together with :mod:`analysis.stages.timeline`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

from analysis.pipeline.frames import colour_frames
from analysis.stages.models import StageModels
from analysis.stages.timeline import StageTimeline, consensus, min_end_run, nearest_sample, redate_onsets, run_state_machine
from recorder.arrays import check_shape
from recorder.video import DamagedSegment

COMBINE = ("active", "neighbours")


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


def window_cells(models: StageModels, k: int, combine: str) -> list[int]:
    """The cells whose predictions are read at active stage ``k`` (single: the one model)."""
    if models.mode == "single":
        return [min(models.models)]
    return [k] if combine == "active" else [c for c in (k - 1, k, k + 1) if c in models.models]


def read_stage(k: int, probs: Mapping[int, np.ndarray], combine: str) -> tuple[np.ndarray, np.ndarray]:
    """Stage ``(...)`` and probability ``(...)`` at active stage ``k`` from the ``(..., n_stages)``
    probabilities of :func:`window_cells` (``active`` or single: the one cell's most probable stage)."""
    if combine == "active" or len(probs) == 1:
        (p,) = probs.values()
        best = p.argmax(axis=-1)
        return best + 1, np.take_along_axis(p, best[..., None], axis=-1)[..., 0]
    return neighbour_vote(k, probs)


def views_consensus(k: int, probs: Mapping[int, np.ndarray], have: np.ndarray, rule: str, combine: str) -> np.ma.MaskedArray:
    """``(n,)`` consensus at active stage ``k`` (masked: none) from the cells' ``(V, n, n_stages)``
    per-view probabilities ``probs`` (:func:`window_cells`) and ``(V, n)`` presence ``have``.

    ``all`` and ``majority``: of the stages the views read (:func:`read_stage`, :func:`consensus`);
    ``mean``: the stage read from the views' mean probabilities, so one confident view outweighs
    two hesitant ones (masked where no view has an image).
    """
    have = check_shape("have", np.asarray(have, bool), ("V", "n"))
    if rule != "mean":
        stage, _ = read_stage(k, probs, combine)
        return consensus(np.ma.array(stage, mask=~have), rule)
    n = have.sum(axis=0)
    mean = {c: np.where(have[..., None], p, 0.0).sum(axis=0) / np.maximum(n, 1)[:, None] for c, p in probs.items()}
    stage, _ = read_stage(k, mean, combine)
    return np.ma.array(stage, mask=n == 0)


def prepare_views(
    ctx_session,
    procedure,
    models: StageModels,
    sets,
    every: int,
    progress: Callable[[int, int], None] | None = None,
    on_damage: Callable[[DamagedSegment], None] | None = None,
):
    """Decode the chosen frames of every view once: ``(V, J, S, S, 3)`` model inputs at the chosen frame
    sets ``(J,)`` (every ``every``-th), ``(V, J)`` presence, and the view names. Only the chosen frames
    are decoded, each at the smallest JPEG reduced size whose crop is still at least the model's input
    size (:meth:`StageModels.reduction`). A frame of a damaged segment is absent (``have`` False) and
    its segment passed to ``on_damage``."""
    session = ctx_session
    rig = session.rig()
    views = [n for n, i in session.streams.items() if i.spec.kind == "colour"]
    chosen = np.arange(0, len(sets), every)
    inputs = np.zeros((len(views), len(chosen), models.imgsz, models.imgsz, 3), np.uint8)
    have = np.zeros((len(views), len(chosen)), bool)
    for v, name in enumerate(views):
        camera = rig[session.streams[name].spec.camera]
        idx = sets.frame_index[name]
        ok = ~np.ma.getmaskarray(idx)[chosen]
        frames, cols = np.ma.getdata(idx)[chosen][ok], np.flatnonzero(ok)
        reduction = models.reduction(camera, procedure)
        for i, frame in colour_frames(session, name, frames, reduction, on_damage):
            at = cols[frames == i]  # the chosen frame sets showing frame i
            inputs[v, at] = models.prepare(frame, camera, procedure, reduction)
            have[v, at] = True
        if progress is not None:
            progress(v + 1, len(views) + 1)
    return inputs, have, chosen, views


class LazyCells:
    """Per-view predictions of each cell, computed in batched chunks only where a cell is asked.

    Frame set ``t`` takes the prediction of the nearest chosen frame set (:func:`nearest_sample`).
    ``combine`` (group only): ``active``, the active cell's own prediction (the thesis), or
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
        combine: str = "active",
        chunk: int = 64,
        *,
        tta: str,
    ) -> None:
        if combine not in COMBINE:
            raise ValueError(f"combine: expected one of {', '.join(COMBINE)}, got {combine!r}")
        self.models, self.inputs, self.have, self.rule, self.chunk = models, inputs, have, rule, chunk
        self.combine, self.tta = combine, tta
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
        cells = window_cells(self.models, k, self.combine)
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
        stage, conf = read_stage(k, self._window(k, cols), self.combine)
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

    def complete(self) -> LazyCells:
        """Run every cell on every chosen frame set (all predictions at once); returns itself."""
        for cell in self.models.models:
            for j in range(0, self.have.shape[1], self.chunk):
                self._compute(cell, j)
        return self

    def decimated(self, every: int, rule: str) -> LazyCells:
        """Cells of :meth:`complete` predictions on every frame set, as if the models had run on every
        ``every``-th only, with the consensus ``rule``: the stage step's result for those settings,
        without running a model again."""
        T = len(self.col)
        chosen = np.arange(0, T, every)
        out = LazyCells(self.models, self.inputs[:, ::every], self.have[:, chosen], chosen, T, rule, self.combine, self.chunk, tta=self.tta)
        out.probs = {k: p[:, chosen] for k, p in self.probs.items()}
        out.done = {k: d[chosen].copy() for k, d in self.done.items()}
        return out

    def consensus_at(self, cell: int, t: int) -> int | None:
        j = self.col[t]
        if j < 0:
            return None
        cols = np.array([j])
        c = views_consensus(cell, self._window(cell, cols), self.have[:, cols], self.rule, self.combine)
        return None if np.ma.getmaskarray(c)[0] else int(np.ma.getdata(c)[0])


def infer(
    models: StageModels, inputs: np.ndarray, have: np.ndarray, chosen: np.ndarray, T: int, settings, cells: LazyCells | None = None
) -> tuple[StageTimeline, LazyCells]:
    """The stage timeline: the active cell's model or its neighbours' vote (group) or the single
    model, consensus, stability filter (a run open at the recording's end: ``settings.end_share``), and
    (``settings.onset`` ``soft``) :func:`redate_onsets`.
    ``cells``: predictions made already (:meth:`LazyCells.decimated`, for tuning), else made here."""
    if cells is None:
        cells = LazyCells(models, inputs, have, chosen, T, settings.consensus, settings.combine, tta=settings.tta)
    at_end = min_end_run(settings.end_share, settings.n_stable)
    if models.mode == "single":
        timeline = run_state_machine(lambda k, t: cells.consensus_at(0, t), T, settings.n_stable, "single", settings.tolerance, at_end)
    else:
        timeline = run_state_machine(cells.consensus_at, T, settings.n_stable, "group", settings.tolerance, at_end)
    if settings.onset == "soft":
        timeline = redate_onsets(timeline, cells.evidence)
    return timeline, cells
