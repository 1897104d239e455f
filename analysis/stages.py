"""Stages step: the assembly stage at every frame set from all views (thesis 3.2.3-3.2.4).

Every view's fixture crop is classified; a *consensus* exists when all views agree (or a majority,
by setting). In ``group`` mode the active cell k (the model over stages k-1, k, k+1) moves forward
after ``n_stable`` consecutive frame sets of consensus k+1, backward after as many of k-1 (rework,
flagged); the end cells cover two stages. ``single`` mode uses one model over all stages with the
same stability filter. The models run on every ``every``-th frame set, batched; the state holds in
between. Output ``analysis/stages.parquet`` (per-view class and confidence, consensus, active
stage) and ``analysis/stages.json`` (transitions).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from analysis.context import StepContext
from analysis.stage_models import StageModels
from analysis.sync import OUTPUT as SYNC_OUTPUT
from analysis.sync import read_frame_sets

OUTPUT = "stages.parquet"
TRANSITIONS = "stages.json"


def consensus(pred: np.ndarray, rule: str) -> np.ma.MaskedArray:
    """``(V, T)`` per-view stages (masked = no prediction) -> ``(T,)`` consensus (masked = none).

    ``all``: every view that predicted agrees and all views predicted; ``majority``: more than
    half of the views agree.
    """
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


def run_state_machine(consensus_of: Callable[[int], np.ma.MaskedArray], T: int, n_stable: int, mode: str) -> StageTimeline:
    """Apply the stability filter and the sliding rule.

    ``consensus_of(k)`` is the ``(T,)`` consensus sequence of the model for active stage ``k``
    (the same sequence for every ``k`` in single mode). Only a consensus different from the active
    stage counts; in group mode a cell knows only k - 1 and k + 1. A transition is *confirmed* at
    the ``n_stable``-th frame set of the run (``confirmed_index``: what a live view can know) and
    dated from the run's first frame set (``set_index``: the active timeline changes there).
    """
    active = np.empty(T, np.int64)
    used = np.empty(T, np.int64)
    cons = np.ma.masked_all(T, dtype=np.int64)
    state, run_stage, run = 1, None, 0
    transitions = []
    for t in range(T):  # a state machine: each frame set depends on the state the last one left
        seq = consensus_of(state)
        used[t] = state
        c = None if np.ma.getmaskarray(seq)[t] else int(np.ma.getdata(seq)[t])
        if c is not None:
            cons[t] = c
        if c is None or c == state or (mode == "group" and abs(c - state) != 1):
            run_stage, run = None, 0
        else:
            run = run + 1 if c == run_stage else 1
            run_stage = c
            if run >= n_stable:
                onset = t - run + 1
                kind = "forward" if c > state else "backward (rework)"
                transitions.append({"set_index": onset, "confirmed_index": t, "from": state, "to": c, "kind": kind})
                active[onset:t] = c  # offline, the new stage is dated from the first frame set of its stable run
                state, run_stage, run = c, None, 0
        active[t] = state
    return StageTimeline(active, used, cons, transitions)


def predict_views(ctx: StepContext, models: StageModels, sets, every: int) -> tuple[dict[int, np.ma.MaskedArray], dict[int, np.ndarray], list[str]]:
    """Per cell: ``(V, T)`` predicted stages and confidences on every ``every``-th frame set."""
    session = ctx.session
    rig = session.rig()
    views = [n for n, i in session.streams.items() if i.spec.kind == "colour"]
    T = len(sets)
    chosen = np.arange(0, T, every)
    crops = np.zeros((len(views), len(chosen), models.imgsz, models.imgsz, 3), np.uint8)
    have = np.zeros((len(views), len(chosen)), bool)
    for v, name in enumerate(views):
        camera = rig[session.streams[name].spec.camera]
        idx = sets.frame_index[name]
        want = {int(idx.data[t]): j for j, t in enumerate(chosen) if not np.ma.getmaskarray(idx)[t]}
        if not want:
            continue
        for i, frame in enumerate(session.frames(name, 0, max(want) + 1)):
            j = want.get(i)
            if j is not None:
                crops[v, j] = models.prepare(frame, camera, ctx.procedure)
                have[v, j] = True
        ctx.progress(v + 1, len(views) + 1)
    preds, confs = {}, {}
    for cell in models.models:
        p = np.zeros((len(views), T), np.int64)
        c = np.full((len(views), T), np.nan)
        m = np.ones((len(views), T), bool)
        for v in range(len(views)):
            stage, conf = models.predict(cell, crops[v, have[v]])
            cols = chosen[have[v]]
            # hold each prediction until the next evaluated frame set
            filled = np.searchsorted(cols, np.arange(T), side="right") - 1
            ok = filled >= 0
            full_stage = np.zeros(T, np.int64)
            full_conf = np.full(T, np.nan)
            full_stage[ok] = stage[filled[ok]]
            full_conf[ok] = conf[filled[ok]]
            p[v], c[v], m[v] = full_stage, full_conf, ~ok
        preds[cell] = np.ma.array(p, mask=m)
        confs[cell] = c
    return preds, confs, views


def run(ctx: StepContext) -> list[str]:
    """The pipeline step (see the module docstring)."""
    s = ctx.procedure.settings.stages
    models = StageModels(Path(s.models))
    sets = read_frame_sets(ctx.analysis_dir / SYNC_OUTPUT)
    preds, confs, views = predict_views(ctx, models, sets, s.every)
    T = len(sets)
    cons_by_cell = {k: consensus(p, s.consensus) for k, p in preds.items()}
    if models.mode == "single":
        timeline = run_state_machine(lambda k: cons_by_cell[0], T, s.n_stable, "single")
        cell_at = np.zeros(T, np.int64)
    else:
        timeline = run_state_machine(lambda k: cons_by_cell[k], T, s.n_stable, "group")
        cell_at = timeline.used
    cols_t = np.arange(T)
    stacked = np.ma.stack([preds[k] for k in sorted(preds)])  # (cells, V, T)
    order = {k: i for i, k in enumerate(sorted(preds))}
    pick = np.array([order[int(k)] for k in cell_at])
    per_view = stacked[pick, :, cols_t].T  # (V, T)
    per_conf = np.stack([confs[k] for k in sorted(confs)])[pick, :, cols_t].T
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
