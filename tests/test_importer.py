"""Import of video files as a SESSION: what is refused, before anything is written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from recorder.errors import AsmcheckError


def test_import_rejects_mismatched_videos(tmp_path: Path) -> None:
    import av

    from recorder.importer import import_videos
    from recorder.rig import default_rig, save_rig

    video = tmp_path / "v.mkv"
    with av.open(str(video), "w") as c:
        s = c.add_stream("mjpeg", rate=30)
        s.width, s.height, s.pix_fmt = 64, 48, "yuvj420p"
        for _ in range(3):
            for p in s.encode(av.VideoFrame.from_ndarray(np.zeros((48, 64, 3), np.uint8), format="bgr24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    rig = save_rig(default_rig(), tmp_path / "rig.json")
    with pytest.raises(AsmcheckError, match="has 3 cameras but 1 videos"):
        import_videos(tmp_path / "s1", [video], rig)
    with pytest.raises(AsmcheckError, match="is 64x48 but camera 'kinect' is calibrated for 1920x1080"):
        import_videos(tmp_path / "s2", [video, video, video], rig)
    with pytest.raises(AsmcheckError, match="video file not found"):
        import_videos(tmp_path / "s3", [tmp_path / "none.mp4"], rig)
    assert not any((tmp_path / name).exists() for name in ("s1", "s2", "s3"))
