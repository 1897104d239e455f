"""The live Rerun view of a recording: views, prompts and the live stage; its viewer on loopback only."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import small_rig

from recorder.config import load_procedure


def test_live_view_logs_views_prompts_and_stage(tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    from review.live_view import LIVE_STAGE, LiveView

    rig = small_rig()
    rrd = tmp_path / "live.rrd"
    view = LiveView(rig, load_procedure(), save=rrd)
    for k in range(5):
        images = {cam.name: np.full((cam.height, cam.width, 3), 40 * k, np.uint8) for cam in rig}
        images["kinect_depth"] = np.zeros((64, 96), np.uint16)
        view.on_frame_set(10**9 + k * 200_000_000, images)
    view.on_event({"host_time_ns": 10**9 + 300_000_000, "kind": "prompt", "text": "Please proceed to Area 1"})
    view.on_event({"host_time_ns": 10**9 + 500_000_000, "kind": "live", "trigger": "stage", "value": 2})
    view.close()
    store = RrdReader(str(rrd)).stream().collect()
    images = store.reader(index="time", contents="/world/cams/left/image").to_arrow_table()
    assert len(images) == 5
    texts = store.reader(index="time", contents="/events").to_arrow_table().column("/events:TextLog:text").to_pylist()
    assert ["Please proceed to Area 1"] in texts
    stage = store.reader(index="time", contents=f"/{LIVE_STAGE}").to_arrow_table().column(f"/{LIVE_STAGE}:Scalars:scalars").to_pylist()
    assert [v for v in stage if v] == [[2.0]]


@pytest.mark.slow
def test_live_viewer_listens_on_loopback_only(tmp_path: Path) -> None:
    from review.live_view import LiveView, start_viewer
    from review.viewer import free_port

    port = free_port()
    viewer = start_viewer("127.0.0.1", port, web=True)
    try:
        listening = subprocess.run(["ss", "-ltnp"], capture_output=True, text=True).stdout
        lines = [ln for ln in listening.splitlines() if f"pid={viewer.process.pid}," in ln]
        assert lines and all("127.0.0.1:" in ln for ln in lines), lines
        view = LiveView(small_rig(), load_procedure(), url=viewer.url)
        view.on_frame_set(10**9, {"left": np.zeros((64, 96, 3), np.uint8)})
        view.close()
        assert viewer.process.poll() is None
        again = start_viewer("127.0.0.1", port, web=True)  # a viewer already listening is reused, not started twice
        assert again.process is None
    finally:
        viewer.stop()
