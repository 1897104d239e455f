from __future__ import annotations

from pathlib import Path

import pytest
import tomli_w
import tomllib

from recorder.config import (
    Settings,
    default_procedure_path,
    load_procedure,
    procedure_from_dict,
    procedure_to_toml,
    read_toml,
    settings_table,
)
from recorder.errors import ConfigError


def test_default_procedure_has_thesis_values() -> None:
    proc = load_procedure()
    assert [s.id for s in proc.stages] == [1, 2, 3, 4, 5, 6]
    assert [(a.from_stage, a.to_stage) for a in proc.actions] == [(1, 2), (2, 3), (3, 4), (4, 5), (5, 6)]
    assert [a.id for a in proc.areas] == [1, 2, 3, 4, 5]
    s = proc.settings
    assert s.fusion.depth_weight == 0.2
    assert s.smoothing.window == 5
    assert s.stages.n_stable == 10
    assert s.keypoints.detection_confidence == 0.9
    assert s.keypoints.max_hands == 1
    assert s == Settings()  # the shipped file states exactly the code defaults
    keys = [row[0] for row in settings_table(s)]
    assert "settings.fusion.depth_weight" in keys and "settings.stages.n_stable" in keys


def test_toml_round_trip() -> None:
    proc = load_procedure(overrides=["settings.fusion.depth_weight=0.35", 'templates.dir="my templates"'])
    again = procedure_from_dict(tomllib.loads(procedure_to_toml(proc)))
    assert again == proc
    assert again.settings.fusion.depth_weight == 0.35


def _write(tmp_path: Path, edit) -> Path:
    data = read_toml(default_procedure_path())
    edit(data)
    path = tmp_path / "proc.toml"
    path.write_text(tomli_w.dumps(data))
    return path


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["settings"]["fusion"].update(depth_wieght=0.3), r"unknown key 'settings\.fusion\.depth_wieght' \(did you mean 'depth_weight'\?\)"),
        (lambda d: d["settings"]["smoothing"].update(window="five"), r"settings\.smoothing\.window: expected an integer, got 'five'"),
        (lambda d: d["settings"]["keypoints"].update(detection_confidence=1.5), r"detection_confidence: expected a number >= 0\.0 and <= 1\.0, got 1\.5"),
        (lambda d: d["settings"]["stages"].update(consensus="most"), r"settings\.stages\.consensus: expected one of 'all', 'majority', 'mean', got 'most'"),
        (lambda d: d["settings"]["sync"].update(tolerance_periods=0), r"tolerance_periods: expected a number > 0\.0 and <= 1\.0"),
        (lambda d: d["actions"][2].update(area=9), r"actions\[2\]\.area: no work area with id 9"),
        (lambda d: d["actions"].pop(), "expected 5 actions"),
        (lambda d: d["areas"][0].update(center_m=[0.1, 0.2]), r"areas\[0\]\.center_m: expected a list of 3 numbers, got 2 values"),
        (lambda d: d["stages"][0].pop("name"), r"missing key 'stages\[0\]\.name'"),
        (lambda d: d.update(colour="red"), r"unknown key 'colour'"),
    ],
)
def test_bad_procedure_names_file_and_key(tmp_path: Path, edit, message: str) -> None:
    path = _write(tmp_path, edit)
    with pytest.raises(ConfigError, match=message) as info:
        load_procedure(path)
    assert info.value.message.startswith(str(path))


def test_bad_override_is_checked_like_the_file() -> None:
    with pytest.raises(ConfigError, match=r"settings\.fusion\.depth_weight: expected a number >= 0\.0, got -1") as info:
        load_procedure(overrides=["settings.smoothing.window=3", "settings.fusion.depth_weight=-1"])
    assert info.value.path is None  # the flag is to blame, not the file
    assert info.value.message.startswith("--set settings.fusion.depth_weight=-1: ")
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        load_procedure(overrides=["settings.fusion.depth_weight"])
    with pytest.raises(ConfigError, match=r"unknown key 'settings\.fusion\.lambda'"):
        load_procedure(overrides=["settings.fusion.lambda=0.1"])


def test_unreadable_procedure(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="procedure file not found"):
        load_procedure(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [unclosed")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_procedure(bad)


def test_renamed_keys_and_values_still_load_with_a_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    def old_names(d: dict) -> None:
        d["settings"]["stages"]["fusion"] = d["settings"]["stages"].pop("combine")
        d["settings"]["stages"]["fusion"] = "active"
        d["settings"]["smoothing"]["method"] = "thesis"

    path = _write(tmp_path, old_names)
    with caplog.at_level("WARNING", logger="recorder.config"):
        proc = load_procedure(path)
    assert proc.settings.stages.combine == "active"
    assert proc.settings.smoothing.method == "trailing-mean"
    messages = [r.getMessage() for r in caplog.records]
    assert any("settings.stages.fusion is now called settings.stages.combine" in m for m in messages)
    assert any("'thesis' is now called 'trailing-mean'" in m for m in messages)
    assert "fusion" not in procedure_to_toml(proc).split("[settings.stages]")[1].split("[")[0]


def test_old_names_and_overrides_in_either_spelling(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    def old_names(d: dict) -> None:
        d["settings"]["stages"]["fusion"] = d["settings"]["stages"].pop("combine")
        d["settings"]["smoothing"]["method"] = "thesis"

    old_file = _write(tmp_path, old_names)  # e.g. the procedure.toml of a session recorded before the rename
    proc = load_procedure(old_file, ["settings.stages.combine=active", "settings.smoothing.method=savgol"])
    assert (proc.settings.stages.combine, proc.settings.smoothing.method) == ("active", "savgol")
    with caplog.at_level("WARNING", logger="recorder.config"):
        proc = load_procedure(None, ["settings.stages.fusion=active", "settings.smoothing.method=thesis"])
    assert (proc.settings.stages.combine, proc.settings.smoothing.method) == ("active", "trailing-mean")
    messages = [r.getMessage() for r in caplog.records]
    assert "--set settings.stages.fusion: now called settings.stages.combine (the old name still works)" in messages
    assert "--set settings.smoothing.method=thesis: the value is now called 'trailing-mean' (the old value still works)" in messages


def test_old_and_new_name_together_are_refused(tmp_path: Path) -> None:
    path = _write(tmp_path, lambda d: d["settings"]["stages"].update(fusion="active"))
    with pytest.raises(ConfigError, match=r"settings\.stages\.fusion and settings\.stages\.combine are both set"):
        load_procedure(path)
