"""Rig files of other tools: Anipose TOML, OpenCV YAML and the reference code's .dat files, to and from a Rig."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_DATA

from recorder.rig import default_rig
from recorder.rig_formats import rig_from_anipose, rig_from_dat, rig_from_opencv_yaml, rig_to_anipose, write_opencv_yaml


def test_formats_round_trip(tmp_path: Path) -> None:
    rig = default_rig()
    (tmp_path / "a.toml").write_text(rig_to_anipose(rig))
    write_opencv_yaml(rig, tmp_path / "a.yml")
    for back in (rig_from_anipose(tmp_path / "a.toml"), rig_from_opencv_yaml(tmp_path / "a.yml")):
        assert back.names == rig.names and back.world_camera == rig.world_camera
        for a, b in zip(rig, back):
            np.testing.assert_allclose(a.K, b.K, atol=1e-9)
            np.testing.assert_allclose(a.R, b.R, atol=1e-9)
            np.testing.assert_allclose(a.t, b.t, atol=1e-9)
            assert a.image_size == b.image_size


HANDS = SHARED_DATA / "hands" / "stereo_clip" / "camera_parameters"


@pytest.mark.skipif(not HANDS.is_dir(), reason=f"reference rig files not found at {HANDS}")
def test_reference_dat_import() -> None:
    rig = rig_from_dat(HANDS, (720, 720), unit_m=1.0)
    assert rig.names == ("c0", "c1") and rig.world_camera == "c0"
    assert 900 < rig["c1"].K[0, 0] < 950 and rig["c1"].dist.shape == (5,)
    np.testing.assert_allclose(rig["c0"].R, np.eye(3), atol=1e-12)
    # the file also states cam0 -> cam1 directly, below a comment: our re-basing must agree with it
    text = (HANDS / "rot_trans_c1.dat").read_text().split("#below", 1)[1]
    nums = [float(v) for v in text.split(":", 1)[1].replace("T:", " ").split()]
    np.testing.assert_allclose(rig["c1"].R, np.array(nums[:9]).reshape(3, 3), atol=2e-6)
    np.testing.assert_allclose(rig["c1"].t, nums[9:12], atol=2e-5)
