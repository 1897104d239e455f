"""The duration check's false alarms on real hands: FPHA's subjects as operators of one 'procedure'.

Each subject in turn gives the template: the first k sequences of every action it performed k times
or more, one repetition per index. Every other subject's sequences of those actions are then
checked as a session's actions would be: each duration against the template's median, relative to
that subject's pace (the median ratio over all its sequences). A correct repetition that falls
under the bound is a false alarm. Printed per pair of subjects: the bound from the repetitions
(uncapped), the false-alarm share at the bound the score step uses (never above the cap) and at the
cap alone.

    .venv/bin/python tools/duration_spread.py ../shared/data/fpha --subjects Subject_1 Subject_2 Subject_3
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np

from analysis.similarity.motion_data import load_fpha
from analysis.verdict.durations import bound_from_durations, pace_ratios

FPS = 30.0  # FPHA's frame rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("fpha", type=Path, help="folder holding Hand_pose_annotation_v1")
    ap.add_argument("--subjects", nargs="+", default=None, help="e.g. Subject_1 Subject_2 (default: every subject)")
    ap.add_argument("--k", type=int, default=3, help="repetitions in the template")
    ap.add_argument("--rate", type=float, default=0.01, help="settings.score.false_alarm_rate")
    ap.add_argument("--cap", type=float, default=0.75, help="settings.score.duration_bound")
    args = ap.parse_args()
    seconds: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for m in load_fpha(args.fpha, args.subjects):
        seconds[m.subject][m.action].append(m.frames / FPS)
    print(f"k = {args.k}, rate {args.rate:g}, cap {args.cap:g}")
    print("template    test        sequences  bound (uncapped)  false alarms at the bound used  at the cap alone")
    for t in sorted(seconds):
        actions = sorted(a for a, ds in seconds[t].items() if len(ds) >= args.k)
        D = np.array([seconds[t][a][: args.k] for a in actions]).T  # (k, n)
        free = bound_from_durations(D, args.rate, 1.0).bound
        used = bound_from_durations(D, args.rate, args.cap).bound
        reference = dict(zip(actions, np.median(D, axis=0), strict=True))
        for s in sorted(seconds):
            if s == t:
                continue
            d = [(x, reference[a]) for a in actions for x in seconds[s].get(a, [])]
            q = pace_ratios(np.array([x for x, _ in d]), np.array([r for _, r in d]))
            print(f"{t:<11} {s:<11} {len(q):>9}  {free:>16.3f}  {np.mean(q < used):>30.3f}  {np.mean(q < args.cap):>16.3f}")


if __name__ == "__main__":
    main()
