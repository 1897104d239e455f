"""Live analysis during a recording: the hand found in the views moves the operator's prompts on (real clip)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import DETECTION, REPO, SHARED_DATA, needs_hand_model

from recorder.config import procedure_from_dict, procedure_to_toml, read_toml
from recorder.session import open_session

CLIP = SHARED_DATA / "hands" / "stereo_clip"


@needs_hand_model
@pytest.mark.slow
@pytest.mark.skipif(not CLIP.is_dir(), reason=f"real two-camera clip not found at {CLIP}")
def test_live_analysis_sees_the_real_hand_enter_an_area(tmp_path: Path) -> None:
    """Replay the real clip as a live source; live analysis moves the prompts on when the hand enters area 1."""
    from analysis.pipeline.live_analysis import LiveAnalysis
    from recorder.importer import import_videos

    media = CLIP / "media"
    session_path = import_videos(tmp_path / "clip", [media / "cam0_test.mp4", media / "cam1_test.mp4"], CLIP / "camera_parameters")
    session = open_session(session_path)
    rig = session.rig()
    loose = procedure_from_dict(read_toml(session_path / "procedure.toml"), overrides=[DETECTION])
    probe = LiveAnalysis(rig, loose)
    palms = []
    frames = {name: list(session.frames(name, 0, 120)) for name in session.streams}
    ts = session.timestamps(rig.names[0]).host_time_ns
    for i in range(0, 120, 6):
        px = probe.hand_px({n: f[i] for n, f in frames.items()}, int((ts[i] - ts[0]) // 1_000_000))
        if np.isfinite(px[:, 0, 0]).all():
            from analysis.hands.fusion import fuse_points

            palms.append(np.nanmean(fuse_points(rig, px[:, [0, 5, 9, 13, 17]], None).X, axis=0))
    probe.close()
    assert len(palms) >= 8
    palms = np.array(palms)
    centre = (palms.min(axis=0) + palms.max(axis=0)) / 2  # the clip's calibration is not in metres: size the area from the hand's path
    size = 1.5 * np.ptp(palms, axis=0) + 0.1
    data = read_toml(session_path / "procedure.toml")
    data["areas"][0]["center_m"] = [float(v) for v in centre]
    data["areas"][0]["size_m"] = [float(v) for v in size]
    for a in data["areas"][1:]:
        a["center_m"] = [float(centre[0]) + 10 * float(size.max()), float(centre[1]), float(centre[2])]
    proc = procedure_from_dict(data, overrides=[DETECTION])
    toml = tmp_path / "procedure.toml"
    toml.write_text(procedure_to_toml(proc))
    out = tmp_path / "live"
    r = subprocess.run(
        [sys.executable, "-m", "asmcheck", "record", str(out), "--source", f"replay:{session_path}", "--live", "--procedure", str(toml)],
        capture_output=True, text=True, cwd=REPO, timeout=300, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    live = [e for e in events if e["kind"] == "live"]
    assert live and live[0]["trigger"] == "area" and live[0]["value"] == 1
    prompts = [e["text"] for e in events if e["kind"] == "prompt"]
    assert prompts[:2] == [proc.actions[0].prompt, "Recording initiated"]
    assert open_session(out).complete
