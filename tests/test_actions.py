"""Action segmentation: each action from its stage transition and the hand's visits to the work areas."""

from __future__ import annotations

import numpy as np
from assembly_fakes import ENDS, PROC, REWORK, SWAP_JUMP, TIME_NS, correct_palm, forward, skip_palm, swap_jump_palm, swap_palm, transitions

from analysis.verdict.actions import in_area, segment_actions


def _rows(acts: dict) -> list[tuple]:
    return [(a["action"], a["start_set"], a["end_set"], a["start_from"], a["flags"]) for a in acts["actions"]]


def test_a_correct_assembly_starts_each_action_when_the_hand_enters_its_area() -> None:
    acts = segment_actions(PROC, forward(ENDS), correct_palm(), TIME_NS)
    assert _rows(acts) == [(a.id, (0 if k == 0 else ENDS[k - 1]) + 10, ENDS[k], f"hand entered area {a.area}", []) for k, a in enumerate(PROC.actions)]
    assert acts["missing"] == [] and acts["flags"] == []
    assert [a["end_ns"] for a in acts["actions"]] == [int(TIME_NS[e]) for e in ENDS]


def test_a_skipped_action_shows_as_a_visit_to_the_next_area_first() -> None:
    """Action 3 never done: the stage model follows the parts it sees, so every later action is one early."""
    acts = segment_actions(PROC, forward([40, 80, 120, 160]), skip_palm(), TIME_NS)
    assert _rows(acts) == [
        (1, 10, 40, "hand entered area 1", []),
        (2, 50, 80, "hand entered area 2", []),
        (3, 80, 120, "end of previous action", ["hand went to area 4 (action 4's part) before area 3"]),
        (4, 120, 160, "end of previous action", ["hand went to area 5 (action 5's part) before area 4"]),
    ]
    assert acts["missing"] == [5]
    assert acts["flags"] == [
        "action 5 never completed",
        "action 3 hand went to area 4 (action 4's part) before area 3",
        "action 4 hand went to area 5 (action 5's part) before area 4",
    ]


def test_swapped_actions_show_as_a_visit_to_the_later_area_first() -> None:
    acts = segment_actions(PROC, forward(ENDS), swap_palm(), TIME_NS)
    assert _rows(acts)[1:3] == [
        (2, 70, 80, "hand entered area 2", ["hand went to area 3 (action 3's part) before area 2"]),
        (3, 80, 120, "end of previous action", []),
    ]
    assert acts["flags"] == ["action 2 hand went to area 3 (action 3's part) before area 2"]


def test_a_visit_to_a_passed_over_area_belongs_to_the_action_passed_over() -> None:
    """Actions 2 and 3 swapped, the stage jumping 2 -> 4 when part 3 goes on: part 2 is fetched during action 4's time."""
    acts = segment_actions(PROC, transitions(SWAP_JUMP), swap_jump_palm(), TIME_NS)
    assert _rows(acts) == [(1, 10, 40, "hand entered area 1", []), (4, 130, 160, "hand entered area 4", []), (5, 170, 200, "hand entered area 5", [])]
    assert acts["missing"] == [2, 3]
    assert acts["late"] == [{"action": 2, "name": "insert shaft", "area": 2, "during": 4, "visited_set": 90}]
    late = "action 2 never completed (the hand went to its area during action 4)"
    assert acts["flags"] == ["stage jumped 2 -> 4 at frame set 80", late, "action 3 never completed"]


def test_rework_repeats_the_action_after_the_backward_step() -> None:
    acts = segment_actions(PROC, transitions(REWORK), None, TIME_NS)  # no hand: every action starts where the one before ended
    assert [(a["action"], a["start_set"], a["end_set"], a["flags"]) for a in acts["actions"]] == [
        (1, 0, 40, []),
        (2, 40, 80, []),
        (2, 100, 130, ["repeated"]),
        (3, 130, 170, []),
        (4, 170, 200, []),
        (5, 200, 220, []),
    ]
    assert all(a["start_from"] == "end of previous action" for a in acts["actions"])
    assert acts["flags"] == ["stage went back 3 -> 2 at frame set 100 (rework)", "action 2 repeated"]


def test_an_incomplete_assembly_misses_its_last_action() -> None:
    acts = segment_actions(PROC, forward(ENDS[:4]), correct_palm(), TIME_NS)
    assert [a["action"] for a in acts["actions"]] == [1, 2, 3, 4]
    assert acts["missing"] == [5] and acts["flags"] == ["action 5 never completed"]


def test_actions_from_transitions_and_the_hand() -> None:
    T = 200
    time_ns = np.arange(T) * 33_333_333
    palm = np.full((T, 3), np.nan)
    area2 = np.array(PROC.area(2).center_m) - [0.0, 0.0, 0.08]  # 8 cm above bin 2
    palm[60:70] = area2
    assert in_area(palm[60:61], PROC.area(2)).all() and not in_area(palm[:1], PROC.area(2)).any()
    changes = [
        {"set_index": 50, "from": 1, "to": 2},
        {"set_index": 90, "from": 2, "to": 3},
        {"set_index": 120, "from": 3, "to": 2},  # rework: the part is taken out again
        {"set_index": 150, "from": 2, "to": 3},
    ]
    result = segment_actions(PROC, changes, palm, time_ns)
    acts = result["actions"]
    assert [(a["action"], a["start_set"], a["end_set"]) for a in acts] == [(1, 0, 50), (2, 60, 90), (2, 120, 150)]
    assert acts[1]["start_from"] == "hand entered area 2" and acts[0]["start_from"] == "end of previous action"
    assert acts[2]["flags"] == ["repeated"]
    assert result["missing"] == [3, 4, 5]
    assert any("went back 3 -> 2" in f for f in result["flags"]) and any("action 5 never completed" in f for f in result["flags"])


def test_first_visit_in_a_window_shorter_than_the_dwell():
    from analysis.verdict.actions import first_visit

    assert first_visit(np.zeros(0, bool), 3) is None and first_visit(np.ones(2, bool), 3) is None
    assert first_visit(np.array([False, True, True, True]), 3) == 1


def test_a_pass_over_another_bin_is_not_a_visit_a_dwell_is() -> None:
    """At 10 frame sets a second, the palm over bin 2 for 0.4 s before it reaches bin 1 is a pass on the way;
    for 0.6 s it is a visit to action 2's area before action 1's own."""
    from assembly_fakes import above

    def flags_with_bin_2(frames: int) -> list[str]:
        palm = correct_palm()
        palm[2 : 2 + frames] = above(2)
        return segment_actions(PROC, forward(ENDS), palm, TIME_NS)["actions"][0]["flags"]

    assert flags_with_bin_2(4) == []
    assert flags_with_bin_2(6) == ["hand went to area 2 (action 2's part) before area 1"]
