"""Screenshots of an analysed session's review in the Rerun web viewer, at three moments.

    python tools/review_screenshots.py SESSION OUT_PREFIX [--load-s 90] [--template-tab] [--only NAME ...] [--at NAME=SET ...]

Serves SESSION/analysis/review.rrd on 127.0.0.1 (``review.viewer.serve``), opens the web viewer in
headless Chromium at 1800x1100 (the test suite's ``tests/web_screenshot.py``: Debian's ``chromium``,
SwiftShader WebGL), lets the recording load, and moves the time cursor by clicking the time panel at the
frame set (the served viewer takes no time from its URL and no commands from
``rerun.experimental.ViewerClient``) or, for the failure, the reason's frame set in the reasons log (what
an engineer clicks), then writes ``OUT_PREFIX-action.png`` (the middle of the
action the first reason names, else of the first action), ``OUT_PREFIX-failure.png`` (the first
reason's frame set; left out for a passing session) and ``OUT_PREFIX-end.png`` (the last frame
set); with ``--template-tab`` also ``OUT_PREFIX-template.png``, the "template beside the session"
tab during the action. ``--at NAME=SET ...`` takes ``OUT_PREFIX-NAME.png`` at each frame set SET
instead of those moments, for a session without actions or a verdict (e.g. ``--at start=8 grasp=32
end=71``). The docs' review pictures were made this way.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]

from web_screenshot import click, screenshot  # noqa: E402 - the test suite's helper, beside the repository's code

from analysis.pipeline.sync import OUTPUT as SYNC  # noqa: E402
from analysis.pipeline.sync import read_frame_sets  # noqa: E402
from recorder.errors import AsmcheckError  # noqa: E402
from recorder.file_reading import read_json_object  # noqa: E402
from review.viewer import serve  # noqa: E402


def moments(session: Path) -> dict[str, int]:
    """Frame sets to show: ``action`` (in progress), ``failure`` (the first reason) and ``end``."""
    a = session / "analysis"
    last = len(read_frame_sets(a / SYNC)) - 1
    out: dict[str, int] = {}
    report = read_json_object(a / "report.json", AsmcheckError) if (a / "report.json").exists() else {}
    actions = read_json_object(a / "actions.json", AsmcheckError).get("actions", []) if (a / "actions.json").exists() else []
    failures = [f for f in report.get("failures", []) if "set_index" in f]
    named = [act for act in actions if failures and act["action"] == failures[0].get("action")]
    if named or actions:
        act = (named or actions)[0]
        out["action"] = (int(act["start_set"]) + int(act["end_set"])) // 2
    else:
        out["action"] = last // 2
    if failures:
        out["failure"] = int(failures[0]["set_index"])
    out["end"] = last
    return out


def reason_frames(session: Path) -> list[int]:
    """The frame set of every reason of the verdict (none without a report)."""
    path = session / "analysis" / "report.json"
    report = read_json_object(path, AsmcheckError) if path.exists() else {}
    return [int(f["set_index"]) for f in report.get("failures", []) if "set_index" in f]


SIZE = (1800, 1100)  # page pixels
STREAMS_Y, RULER_X0, RULER_X1 = 1020, 201, 1772  # the time panel at SIZE: the first stream's row, the first and the last frame set
TEMPLATE_TAB = (175, 50)  # the "template beside the session" tab at SIZE
HOLD_S = 4.0  # the time panel click holds the button this long: SwiftShader draws a frame every second or so
REASONS_FRAME_X, REASONS_ROW0_Y, REASONS_ROW_H, REASON_ROWS = 80, 589, 20.6, 5  # the reasons log at SIZE: its frame column, first row, rows in view
CLICK_S = 0.3  # a time button's click: a press held longer is no click to the viewer


def ruler_x(frame: int, last: int) -> float:
    """Page x of frame set ``frame`` on the ruler of a recording whose last frame set is ``last``."""
    return RULER_X0 + (RULER_X1 - RULER_X0) * frame / max(last, 1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("out_prefix")
    ap.add_argument("--load-s", type=float, default=90.0, help="seconds the viewer gets to load the recording before the click")
    ap.add_argument("--template-tab", action="store_true")
    ap.add_argument("--only", nargs="+", help="take only these pictures (action, failure, end, template)")
    ap.add_argument("--at", nargs="+", metavar="NAME=SET", help="take these pictures at these frame sets instead")
    a = ap.parse_args()
    shots = moments(a.session)
    last = shots["end"]
    if a.at:
        chosen = [m.partition("=") for m in a.at]
        if any(not sep or not name or not frame.isdigit() or int(frame) > last for name, sep, frame in chosen):
            ap.error(f"--at takes NAME=SET with SET a frame set from 0 to {last}: {' '.join(a.at)}")
        shots = {name: int(frame) for name, _, frame in chosen}
    todo = [(name, frame, False) for name, frame in shots.items()] + ([("template", shots.get("action", last // 2), True)] if a.template_tab else [])
    todo = [t for t in todo if a.only is None or t[0] in a.only]
    reason_rows = sorted(reason_frames(a.session))  # the reasons log's rows, by frame set
    server = serve(a.session / "analysis" / "review.rrd")
    results = {}
    try:
        for name, frame, tab in todo:
            row = reason_rows.index(frame) if name == "failure" and frame in reason_rows else REASON_ROWS  # the failure: its row in the reasons log

            def move(cdp, frame=frame, tab=tab, row=row) -> None:
                time.sleep(a.load_s)
                if tab:
                    click(cdp, *TEMPLATE_TAB)  # quick: a tab held down is dragged
                if row < REASON_ROWS:
                    click(cdp, REASONS_FRAME_X, REASONS_ROW0_Y + row * REASONS_ROW_H, hold_s=CLICK_S)
                else:
                    click(cdp, ruler_x(frame, last), STREAMS_Y, hold_s=HOLD_S)

            png = Path(f"{a.out_prefix}-{name}.png")
            results[name] = {"frame": frame, **screenshot(server.url, png, wait_s=200, settle_s=20, size=SIZE, on_ready=move), "png": str(png)}
    finally:
        server.stop()
    print(json.dumps(results, indent=1))
    return 0 if all(r["ready"] for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
