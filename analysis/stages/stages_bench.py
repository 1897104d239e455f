"""Stage inference benchmark: frame sets per second of trained stage models on one session.

Each model folder decodes and crops the views once, then runs the stages step's own inference
(:func:`analysis.stages.inference.infer`) with and without the test-time flip, a group also with
each combine; the training seconds per epoch of its manifest are shown beside.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from analysis.pipeline.sync import match_frame_sets
from analysis.stages.inference import COMBINE, infer, prepare_views
from analysis.stages.models import TTA, StageModels
from recorder.session import open_session


def stages_benchmark(model_dirs: list[Path], session_path: Path, every: int = 1) -> dict:
    """Stage inference speed of each model folder on one session, same run: decoding and cropping
    the views, then the models with consensus and the stability filter (frame sets per second), with
    and without the test-time flip (``settings.stages.tta``; a group also with each combine)."""
    session = open_session(session_path)
    procedure = session.procedure()
    settings = dataclasses.replace(procedure.settings.stages, every=every)
    names = list(session.streams)
    sets = match_frame_sets({n: session.timestamps(n).host_time_ns for n in names}, {n: session.streams[n].spec.fps for n in names}, procedure.settings.sync)
    T = len(sets)
    rows = []
    for folder in model_dirs:
        models = StageModels(folder)
        t0 = time.perf_counter()
        inputs, have, chosen, views = prepare_views(session, procedure, models, sets, every)
        t1 = time.perf_counter()
        for cell in models.models:  # the first call of a network is slower: not in the timings
            models.scores(cell, inputs[0, :8], "none")
        epochs = [c["seconds_per_epoch"] for c in models.manifest["cells"].values()]
        combines = COMBINE if models.mode == "group" else ("-",)  # a group both ways: the vote of the neighbours costs more models
        for combine, tta in ((f, a) for f in combines for a in TTA):
            t2 = time.perf_counter()
            timeline, cells = infer(models, inputs, have, chosen, T, dataclasses.replace(settings, tta=tta, **({} if combine == "-" else {"combine": combine})))
            t3 = time.perf_counter()
            rows.append(
                {
                    "models": str(folder),
                    "mode": models.mode,
                    "combine": combine,
                    "tta": tta,
                    "task": models.task,
                    "prepare_s": t1 - t0,
                    "infer_s": t3 - t2,
                    "crops": cells.evaluated,
                    "sets_per_s_infer": T / (t3 - t2),
                    "sets_per_s_total": T / (t1 - t0 + t3 - t2),
                    "train_s_per_epoch": (min(epochs), max(epochs)),
                    "transitions": len(timeline.transitions),
                }
            )
    return {"session": str(session_path), "frame_sets": T, "views": len(views), "every": every, "rows": rows}


def stages_lines(r: dict) -> list[str]:
    """The stage benchmark as a table and a one-line summary."""
    lines = [
        f"session {r['session']}: {r['frame_sets']} frame sets x {r['views']} views, models on every {r['every']}. frame set",
        f"  {'models':<28} {'mode':<7} {'combine':<10} {'tta':<5} {'task':<9} {'decode+crop s':>13} {'infer s':>8} {'crops':>7} "
        f"{'sets/s (infer)':>14} {'sets/s (all)':>12} {'train s/epoch':>16}",
    ]
    for row in r["rows"]:
        lo, hi = row["train_s_per_epoch"]
        ep = f"{lo:.1f}" if abs(hi - lo) < 0.05 else f"{lo:.1f}-{hi:.1f}"
        lines.append(
            f"  {Path(row['models']).name:<28} {row['mode']:<7} {row['combine']:<10} {row['tta']:<5} {row['task']:<9} "
            f"{row['prepare_s']:13.1f} {row['infer_s']:8.1f} {row['crops']:7d} "
            f"{row['sets_per_s_infer']:14.1f} {row['sets_per_s_total']:12.1f} {ep:>16}"
        )
    name = {"-": "", "active": " (active cell)", "neighbours": " (neighbours' vote)"}
    lines.append(
        "stages: "
        + ", ".join(
            f"{Path(row['models']).name} ({row['mode']}{name[row['combine']]}, tta {row['tta']}) {row['sets_per_s_infer']:.0f} frame sets/s"
            for row in r["rows"]
        )
        + " (inference)"
    )
    return lines
