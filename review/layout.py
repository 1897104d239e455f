"""The one entity layout of asmcheck recordings (review and live view) and its default blueprint.

Entity paths mirror the station::

    world                          view coordinates (the Kinect colour frame: x right, y down, z forward)
    world/cams/<cam>               Transform3D (world -> camera) and Pinhole, static
    world/cams/<cam>/image         the camera's video (AssetVideo + VideoFrameReference, or EncodedImage)
    world/cams/<cam>/keypoints     MediaPipe's 2D hand keypoints in that view
    world/cams/<cam>_depth         the Kinect depth as a point cloud (its own, downscaled pinhole)
    world/fixture, world/areas/<id>  the work areas as boxes, static
    world/hand/<slot>              the fused 3D hand (right hand: slot 0), coloured by per-joint quality
    world/template/hand            the standard template's hand for the current action, time-aligned
    template/cams/<cam>/image      the template session's video of the current action, time-aligned
    stages/<view>, stages/consensus, stages/active   stage time series
    actions                        the current action, as a text log at its start and end
    events                         events.jsonl (prompts, faults, operator keys) as a text log

Two timelines: ``frame`` (frame set index) and ``time`` (since the session's first frame set).
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb

APPLICATION_ID = "asmcheck"
FRAME = "frame"
TIME = "time"

# MediaPipe's 21-joint hand: thumb, index, middle, ring, little, and the palm.
HAND_CONNECTIONS = (
    (0, 1), (1, 2), (2, 3), (3, 4),
    (0, 5), (5, 6), (6, 7), (7, 8),
    (0, 9), (9, 10), (10, 11), (11, 12),
    (0, 13), (13, 14), (14, 15), (15, 16),
    (0, 17), (17, 18), (18, 19), (19, 20),
    (5, 9), (9, 13), (13, 17),
)  # fmt: skip
HAND_CLASS = 1


def cam(name: str) -> str:
    """``world/cams/<name>``."""
    return f"world/cams/{name}"


def image(name: str) -> str:
    """``world/cams/<name>/image``."""
    return f"{cam(name)}/image"


def keypoints(name: str) -> str:
    """``world/cams/<name>/keypoints``."""
    return f"{cam(name)}/keypoints"


def depth(name: str) -> str:
    """``world/cams/<name>_depth``: the depth camera's own (downscaled) pinhole and its depth image."""
    return f"{cam(name)}_depth"


def hand(slot: int) -> str:
    """``world/hand/<slot>`` (0: the right hand)."""
    return f"world/hand/{slot}"


def area(area_id: int) -> str:
    """``world/areas/<id>``."""
    return f"world/areas/{area_id}"


FIXTURE = "world/fixture"
TEMPLATE_HAND = "world/template/hand"  # the standard template's hand, time-aligned to the session's actions


def template_image(name: str) -> str:
    """``template/cams/<name>/image``: the template session's video of the current action."""
    return f"template/cams/{name}/image"


STAGES = "stages"
ACTIONS = "actions"
EVENTS = "events"
SCORES = "scores"  # each action's similarity to the template
VERDICT = "verdict"


def stage_series(name: str) -> str:
    """``stages/<name>``: a view's prediction, ``consensus`` or ``active``."""
    return f"{STAGES}/{name}"


def blueprint(cameras: Sequence[str], look_at_m: Sequence[float] | None = None, template: bool = False) -> rrb.Blueprint:
    """Three camera views across the top, the 3D view in the middle, stages and logs below.

    ``look_at_m`` (world frame, metres; e.g. the fixture) is where the 3D view looks from the
    operator's side, half a metre above the table; without it the viewer picks its own eye.
    """
    eye = None
    if look_at_m is not None:
        x, y, z = (float(v) for v in look_at_m)
        eye = rrb.EyeControls3D(position=[x, y + 0.9, z - 0.55], look_target=[x, y, z], eye_up=[0.0, 0.0, -1.0])  # world up is -z
    rows = [rrb.Horizontal(*(rrb.Spatial2DView(origin=cam(c), name=c, contents=["$origin/image", "$origin/keypoints"]) for c in cameras))]
    shares = [2.0]
    if template:
        rows.append(rrb.Horizontal(*(rrb.Spatial2DView(origin=f"template/cams/{c}", name=f"template {c}") for c in cameras)))
        shares.append(1.2)
    return rrb.Blueprint(
        rrb.Vertical(
            *rows,
            rrb.Spatial3DView(origin="world", name="3D", eye_controls=eye),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin=STAGES, name="stages"),
                rrb.Vertical(rrb.TimeSeriesView(origin=SCORES, name="similarity"), rrb.TextLogView(origin=VERDICT, name="verdict")),
                rrb.TextLogView(origin=ACTIONS, name="actions"),
                rrb.TextLogView(origin=EVENTS, name="events"),
                column_shares=[2, 1, 1, 1],
            ),
            row_shares=[*shares, 3.0, 1.5],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="expanded"),
    )
