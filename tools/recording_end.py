"""What the stage timeline's final stage would be if each recording had ended earlier: the evidence for
``settings.stages.end_share``.

    .venv/bin/python tools/recording_end.py SESSION_DIR ...      (folders of analysed simulated sessions)

Every analysed session (``analysis/stages.parquet``) whose models are in single mode (the consensus read
at a frame set does not depend on the active stage; group-mode sessions are counted and left out) is cut after each of its frame sets in turn; the
stability filter runs over the cut consensus with the session's ``n_stable`` and ``tolerance`` and,
for each share, the run still open at the cut is confirmed there when it is long enough
(:meth:`analysis.stages.timeline.StageFilter.close`). Over the frame sets whose workpiece shows a
stage (:func:`recorder.sim.truth.shows_a_stage`), the final stage is compared with the truth's: the
share right, and the cuts where the rule makes it right or wrong against no rule. Also the runs that
broke before ``n_stable``, by the frame sets that showed their stage. Reports, sets no target.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
from pathlib import Path

import numpy as np

from analysis.pipeline.context import read_output_json
from analysis.pipeline.sync import OUTPUT as SYNC
from analysis.pipeline.sync import read_frame_sets
from analysis.stages.step import OUTPUT as STAGES
from analysis.stages.step import TRANSITIONS, read_stages
from analysis.stages.timeline import StageFilter, min_end_run
from recorder.config import load_procedure
from recorder.sim.truth import load_truth, shows_a_stage

SHARES = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def final_stages(cons: list[int | None], n_stable: int, tolerance: int, end_runs: list[int]) -> tuple[np.ndarray, list[int]]:
    """``(len(end_runs), T)`` the final active stage of the recording cut after each frame set, for each
    shortest run at the end; and the frame sets each run that broke had shown its stage."""
    filt, out, broken = StageFilter(n_stable, "single", tolerance), np.empty((len(end_runs), len(cons)), np.int64), []
    for t, c in enumerate(cons):
        before, run = filt._run_stage, filt._run
        filt.step(c)
        if before is not None and filt._run_stage != before and filt.state != before:
            broken.append(run)
        for i, m in enumerate(end_runs):  # the recording cut here: close a copy, the filter goes on
            at_end = copy.copy(filt)
            at_end.close(m)
            out[i, t] = at_end.state
    return out, broken


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    args = ap.parse_args()
    right, better, worse, total, broken = np.zeros(len(SHARES)), np.zeros(len(SHARES), int), np.zeros(len(SHARES), int), 0, []
    sessions = [p.parent.parent for d in args.dirs for p in sorted(d.glob("*/analysis/" + STAGES))]
    group = [s for s in sessions if read_output_json(s, TRANSITIONS, "analyse the session first")["mode"] != "single"]
    sessions = [s for s in sessions if s not in group]
    for session in sessions:
        settings = load_procedure(session / "analysis" / "procedure.toml").settings.stages
        st = read_stages(session / "analysis" / STAGES)
        cons = [None if c is None or (isinstance(c, float) and math.isnan(c)) else int(c) for c in st["consensus"].tolist()]
        sets = read_frame_sets(session / "analysis" / SYNC)
        truth = load_truth(session)["arrays"][sets.reference]
        index = np.ma.getdata(sets.frame_index[sets.reference])
        true_stage, staged = truth["stage"][index].astype(np.int64), shows_a_stage(truth["parts"][index])
        end_runs = [min_end_run(s, settings.n_stable) for s in SHARES]
        final, b = final_stages(cons, settings.n_stable, settings.tolerance, end_runs)
        broken += b
        ok = (final == true_stage)[:, staged]
        right += ok.sum(axis=1)
        better += (ok & ~ok[-1]).sum(axis=1)
        worse += (~ok & ok[-1]).sum(axis=1)
        total += int(staged.sum())
    if not total:
        sys.exit(f"{', '.join(map(str, args.dirs))}: no analysed simulated session with single-mode stage models ({len(group)} in group mode)")
    print(f"{len(sessions)} sessions, {total} cuts at frame sets that show a stage" + (f"; {len(group)} in group mode left out" if group else ""))
    for i, s in enumerate(SHARES):
        print(f"  end_share {s:.1f}: final stage right {right[i] / total:.4f}; against 1.0 right at {better[i]} more cuts, wrong at {worse[i]}")
    counts = np.bincount(np.asarray(broken, np.int64))
    by_length = ", ".join(f"{k}: {n}" for k, n in enumerate(counts) if n)
    print(f"  {len(broken)} runs broke before n_stable; by the frame sets that showed their stage: {by_length}")


if __name__ == "__main__":
    main()
