"""Operator guidance: the prompts follow the hand's areas, the stages and the keys."""

from __future__ import annotations

from recorder.config import load_procedure
from recorder.guidance import ASSEMBLY_COMPLETE, RECORDING_INITIATED, Guide, Trigger


def test_guide_prompts_follow_areas_and_stages() -> None:
    said: list[str] = []
    proc = load_procedure()
    guide = Guide(proc, lambda text, data: said.append(text))
    guide.begin()
    assert said == [proc.actions[0].prompt]
    assert not guide.handle(Trigger("area", proc.actions[1].area))  # the wrong area does nothing
    assert guide.handle(Trigger("area", proc.actions[0].area))
    assert said[-1] == RECORDING_INITIATED
    assert not guide.handle(Trigger("stage", 4))  # not this action's next stage
    assert guide.handle(Trigger("stage", proc.actions[0].to_stage))
    assert said[-1].startswith("Action recording complete, please proceed to Area 2")
    for _ in range(2 * len(proc.actions) - 2):
        guide.handle(Trigger("key"))
    assert said[-1] == ASSEMBLY_COMPLETE and guide.done
    assert len(said) == 2 * len(proc.actions) + 1
