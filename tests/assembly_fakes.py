"""Synthetic inputs of the action and verdict steps for the default procedure: stage transitions and the
right palm's path over 230 frame sets at 10 frame sets per second, for a correct assembly and for the
simulator's deviations."""

from __future__ import annotations

import numpy as np

from recorder.config import load_procedure

PROC = load_procedure()
RATE = 10.0  # frame sets per second
T = 230
ENDS = [40, 80, 120, 160, 200]  # frame sets of the transitions 1 -> 2, ..., 5 -> 6 of a correct assembly
TIME_S = np.arange(T) / RATE
TIME_NS = (TIME_S * 1e9).astype(np.int64)


def forward(ends: list[int]) -> list[dict]:
    """Transitions 1 -> 2 -> ... at the given frame sets (each confirmed 9 frame sets later)."""
    return [{"set_index": e, "confirmed_index": e + 9, "from": k + 1, "to": k + 2, "kind": "forward"} for k, e in enumerate(ends)]


def transitions(steps: list[tuple[int, int, int]]) -> list[dict]:
    """Transitions from ``(set_index, from, to)``, backward ones marked as rework."""
    return [{"set_index": i, "confirmed_index": i + 9, "from": f, "to": t, "kind": "forward" if t > f else "backward (rework)"} for i, f, t in steps]


def above(area_id: int) -> tuple[float, float, float]:
    """The palm 6 cm above a work area's centre (world -z is up)."""
    c = PROC.area(area_id).center_m
    return (c[0], c[1], c[2] - 0.06)


FIXTURE = (PROC.fixture.center_m[0], PROC.fixture.center_m[1], PROC.fixture.center_m[2] - 0.08)


def palm_path(stops: list[tuple[int, tuple[float, float, float] | None]], n: int = T) -> np.ndarray:
    """``(n, 3)`` palm centres, metres: each ``(frame set, position)`` holds from its frame set to the next."""
    out = np.full((n, 3), np.nan)
    for (start, where), (nxt, _) in zip(stops, [*stops[1:], (n, None)]):
        out[start:nxt] = where
    return out


def correct_palm() -> np.ndarray:
    """The hand fetches each action's part (10 frame sets after the action starts) and brings it to the fixture."""
    stops: list[tuple[int, tuple[float, float, float] | None]] = [(0, FIXTURE)]
    for k, a in enumerate(PROC.actions):
        start = 0 if k == 0 else ENDS[k - 1]
        stops += [(start + 10, above(a.area)), (start + 20, FIXTURE)]
    return palm_path(stops)


def skip_palm() -> np.ndarray:
    """Action 3 never done: during 'action 3' the hand fetches part 4 from area 4."""
    stops = [(0, FIXTURE), (10, above(1)), (20, FIXTURE), (50, above(2)), (60, FIXTURE)]
    return palm_path([*stops, (90, above(4)), (100, FIXTURE), (130, above(5)), (140, FIXTURE)])


def swap_palm() -> np.ndarray:
    """Actions 2 and 3 swapped: during action 2 the hand fetches part 3 first."""
    stops = [(0, FIXTURE), (10, above(1)), (20, FIXTURE), (50, above(3)), (60, FIXTURE), (70, above(2)), (78, FIXTURE)]
    return palm_path([*stops, (130, above(4)), (140, FIXTURE), (170, above(5)), (180, FIXTURE)])


SWAP_JUMP = [(40, 1, 2), (80, 2, 4), (160, 4, 5), (200, 5, 6)]  # actions 2 and 3 swapped, seen as a jump when part 3 goes on


def swap_jump_palm() -> np.ndarray:
    """Actions 2 and 3 swapped (:data:`SWAP_JUMP`): part 3 fetched first, part 2 after the jump, during action 4's time."""
    stops = [(0, FIXTURE), (10, above(1)), (20, FIXTURE), (50, above(3)), (60, FIXTURE), (90, above(2)), (100, FIXTURE)]
    return palm_path([*stops, (130, above(4)), (140, FIXTURE), (170, above(5)), (180, FIXTURE)])


REWORK = [(40, 1, 2), (80, 2, 3), (100, 3, 2), (130, 2, 3), (170, 3, 4), (200, 4, 5), (220, 5, 6)]  # part 2 out and in again


def scores_for(acts: dict, bad: int | None = None) -> dict:
    """Score rows of the score step: every action similar to the template (0.9) except ``bad`` (0.2)."""
    rows = []
    for act in acts["actions"]:
        ok = act["action"] != bad
        reason = "" if ok else "similarity 0.2 to the template is below the threshold 0.5 (leave-one-out)"
        rows.append(
            {
                "action": act["action"], "name": act["name"], "start_set": act["start_set"], "end_set": act["end_set"], "scored": True,
                "similarity": 0.9 if ok else 0.2, "per_repetition": [0.9, 0.9, 0.9] if ok else [0.2, 0.1, 0.3], "threshold": 0.5,
                "threshold_source": "leave-one-out", "hand_share": 1.0, "passed": ok, "reason": reason,
            }
        )  # fmt: skip
    return {"actions": rows}
