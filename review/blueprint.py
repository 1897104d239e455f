"""The default blueprint of a review recording: the verdict first, the hand in 3D where the work is.

Tab "review": on the left the verdict (its reasons, each with its time, and below it the reasons log,
where a click on a reason's time moves the timeline there; the similarity per action as bars beside
the threshold), on the right the camera views across the top, the 3D view framed on the
fixture and the work areas from the operator's side, and the stage plot with a marker at every
reason, the actions and the events below. Tab "template beside the session" (where a template is
registered): each camera's template video of the current action beside the session's, and the two
hands in 3D. The depth point cloud and the session's truth are layers hidden by default, one click
away in the blueprint panel (the eye icon of their entity); ``settings.review.show_truth`` shows the
truth.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import rerun.blueprint as rrb

from recorder.config import Procedure
from review import layout

OPERATOR_SIDE = np.array([0.0, 1.0, -1.0]) / np.sqrt(2.0)  # from the work areas towards the operator (+y) and up (-z), 45 degrees
FIELD_OF_VIEW_RAD = np.deg2rad(55.0)  # the viewer's 3D field of view
MIN_EYE_DISTANCE_M = 0.35


HAND_AWAY_M = 0.5  # a fused hand whose median is this far from the work areas' centre was not working there


def work_area_eye(procedure: Procedure, spread: float = 0.8, hand_m: np.ndarray | None = None, on_hand: bool = False) -> rrb.EyeControls3D | None:
    """A 3D eye that frames the fixture and every work area, from the operator's side, 45 degrees
    above the table (world frame: the Kinect colour frame, up is -z, the operator at +y); ``None``
    where the procedure places neither and no hand was fused (the viewer then picks its own eye). The
    widest span fills ``1 / spread`` of the field of view (views wider than tall: below 1).

    ``hand_m``: ``(N, 3)`` fused joints, metres (NaN where not fused). Where their median is more than
    :data:`HAND_AWAY_M` from the boxes' centre (a rig that is not the procedure's station, e.g. an
    imported clip), or with ``on_hand`` (a review without a verdict, in which the work areas play no
    part), the eye frames the hand's 5th-95th percentile extent instead.
    """
    boxes = [b for b in (procedure.fixture, *procedure.areas) if b is not None]
    found = hand_m[np.all(np.isfinite(hand_m), axis=1)] if hand_m is not None else np.empty((0, 3))
    if not boxes and not len(found):
        return None
    if boxes:
        centre = np.array([b.center_m for b in boxes], float)
        half = np.array([b.size_m for b in boxes], float) / 2
        lo, hi = (centre - half).min(axis=0), (centre + half).max(axis=0)
    if len(found) and (on_hand or not boxes or np.linalg.norm(np.median(found, axis=0) - (lo + hi) / 2) > HAND_AWAY_M):
        lo, hi = np.percentile(found, 5, axis=0), np.percentile(found, 95, axis=0)
    target = (lo + hi) / 2
    span = float(np.max(hi - lo))
    distance = max(MIN_EYE_DISTANCE_M, spread * span / (2.0 * np.tan(FIELD_OF_VIEW_RAD / 2)))
    eye = target + distance * OPERATOR_SIDE
    return rrb.EyeControls3D(position=eye.tolist(), look_target=target.tolist(), eye_up=[0.0, 0.0, -1.0])


# the reasons log: each entry's time and frame set, then its text. A click on a time or frame cell of a
# text log row moves the time cursor there (Rerun's text log view draws those cells as time buttons:
# set the timeline, set the time, pause); a markdown link in the verdict document cannot (``recording://``
# links only select, and a ``#when=`` fragment is read only from a Rerun server's dataset segment URL).
REASON_COLUMNS = rrb.TextLogColumns(timeline_columns=[layout.TIME, layout.FRAME], text_log_columns=["body"])


def _hidden(paths: Sequence[str]) -> dict[str, rrb.EntityBehavior]:
    return {p: rrb.EntityBehavior(visible=False) for p in paths}


def _camera_view(camera: str) -> rrb.Spatial2DView:
    contents = ["$origin/image", "$origin/keypoints/**", "$origin/hand", "$origin/crop"]
    return rrb.Spatial2DView(origin=layout.cam(camera), name=camera, contents=contents)


def _review_tab(cameras: Sequence[str], depth_cameras: Sequence[str], eye: rrb.EyeControls3D | None, verdict: bool, show_truth: bool) -> rrb.Container:
    left = rrb.Vertical(
        rrb.TextDocumentView(origin=layout.VERDICT, name="verdict"),
        rrb.TextLogView(origin=layout.REASONS, name="reasons (click a time: the timeline moves there)", columns=REASON_COLUMNS),
        rrb.BarChartView(origin=layout.SIMILARITY, name="similarity per action (grey: threshold)"),
        row_shares=[3.0, 1.4, 1.6],
    )
    truth_hand, truth_stage = ([], []) if show_truth else ([layout.TRUTH_HAND], [layout.TRUTH_STAGE])
    space = rrb.Spatial3DView(origin="world", name="3D", eye_controls=eye, overrides=_hidden([*(layout.depth(c) for c in depth_cameras), *truth_hand]))
    below = rrb.Horizontal(
        rrb.TimeSeriesView(origin=layout.STAGES, name="stages (x: a reason of the verdict)", overrides=_hidden(truth_stage)),
        rrb.TextLogView(origin=layout.ACTIONS, name="actions"),
        rrb.TextLogView(origin=layout.EVENTS, name="events"),
        column_shares=[2.2, 1.2, 1.0],
    )
    right = rrb.Vertical(rrb.Horizontal(*(_camera_view(c) for c in cameras)), space, below, row_shares=[1.7, 3.0, 1.4])
    if not verdict:  # nothing to show on the left (no stages, no template, no verdict)
        return rrb.Vertical(*right.contents, row_shares=[1.7, 3.0, 1.4], name="review")
    return rrb.Horizontal(left, right, column_shares=[1.0, 2.8], name="review")


def _template_tab(cameras: Sequence[str], eye: rrb.EyeControls3D | None) -> rrb.Horizontal:
    rows = [
        rrb.Horizontal(
            rrb.Spatial2DView(origin=f"template/cams/{c}", name=f"template {c}"),
            rrb.Spatial2DView(origin=layout.cam(c), name=f"session {c}", contents=["$origin/image", "$origin/keypoints/**"]),
        )
        for c in cameras
    ]
    hands = rrb.Spatial3DView(
        origin="world",
        name="hands: the session's and the template's (ghost)",
        eye_controls=eye,
        contents=["world/hand/**", "world/template/**", layout.FIXTURE, "world/areas/**"],
    )
    return rrb.Horizontal(rrb.Vertical(*rows), hands, column_shares=[1.6, 1.0], name="template beside the session")


def blueprint(
    cameras: Sequence[str],
    depth_cameras: Sequence[str],
    procedure: Procedure,
    template: bool = False,
    verdict: bool = True,
    hand_m: np.ndarray | None = None,
    show_truth: bool = False,
) -> rrb.Blueprint:
    """The default blueprint (see the module docstring) for the colour ``cameras`` and the cameras of
    the depth streams; ``verdict``: the session has one (else no verdict column); ``hand_m``: the
    fused joints, for :func:`work_area_eye`; ``show_truth``: the truth layers shown (else hidden)."""
    eye = work_area_eye(procedure, hand_m=hand_m, on_hand=not verdict)
    template_tab = [_template_tab(cameras, work_area_eye(procedure, spread=1.6, hand_m=hand_m, on_hand=not verdict))] if template else []  # a narrower view
    tabs = [_review_tab(cameras, depth_cameras, eye, verdict, show_truth), *template_tab]
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=0),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="expanded", timeline=layout.FRAME, play_state="paused"),
    )
