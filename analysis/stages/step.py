"""Stages step: the assembly stage at every frame set from all views (thesis 3.2.3-3.2.4).

Every view's fixture crop is classified and the views' stages are read for the active stage
(:mod:`analysis.stages.inference`); a consensus of the views held for ``n_stable`` frame sets moves
the active stage (:mod:`analysis.stages.timeline`); a view's frame in a damaged segment has no
reading (noted for the report). Output ``analysis/stages.parquet`` (per-view class and probability,
consensus, active stage) and ``analysis/stages.json`` (transitions).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from analysis.device import resolve_device
from analysis.pipeline.context import StepContext, read_output_json, read_output_table
from analysis.pipeline.sync import OUTPUT as SYNC_OUTPUT
from analysis.pipeline.sync import read_frame_sets
from analysis.stages.inference import infer, prepare_views
from analysis.stages.models import StageModels
from analysis.stages.timeline import AT_END
from recorder.errors import SessionError

OUTPUT = "stages.parquet"
TRANSITIONS = "stages.json"


def run(ctx: StepContext, prepare=prepare_views) -> list[str]:
    """The pipeline step (see the module docstring); ``prepare`` makes the model inputs
    (:func:`~analysis.stages.inference.prepare_views`; the pipeline benchmark passes its baseline's)."""
    s = ctx.procedure.settings.stages
    models = StageModels(Path(s.models), resolve_device(ctx.procedure.settings.compute.device))
    sets = read_frame_sets(ctx.analysis_dir / SYNC_OUTPUT)
    T = len(sets)
    inputs, have, chosen, views = prepare(ctx.session, ctx.procedure, models, sets, s.every, ctx.progress, ctx.note_damage)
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
    said = [f"{t['from']}->{t['to']} at set {t['set_index']}" + (AT_END if t.get("at_end") else "") for t in timeline.transitions]
    lines.append("  transitions: " + (", ".join(said) or "none"))
    return lines


def read_stages(path: Path) -> dict[str, np.ndarray]:
    """``stages.parquet`` as arrays."""
    t = read_output_table(path)
    return {c: t.column(c).to_numpy(zero_copy_only=False) for c in t.column_names}


def read_transitions(session_path: Path) -> list[dict]:
    """The stage transitions of ``analysis/stages.json``; a missing or broken file raises
    :class:`~recorder.errors.SessionError` naming it."""
    record = read_output_json(session_path, TRANSITIONS, "analyse the session with stage models first (`asmcheck analyze`)")
    transitions = record.get("transitions")
    if not isinstance(transitions, list):
        raise SessionError(Path(session_path) / "analysis" / TRANSITIONS, "transitions: expected a list; analyse the session with --force")
    return transitions
