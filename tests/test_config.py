from __future__ import annotations

from pathlib import Path

import pytest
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
    path.write_text(_dump(data))
    return path


def _dump(data: dict) -> str:
    """Minimal TOML writer for the edited test dicts (tables of scalars, arrays of tables)."""
    from recorder.config import _toml_value

    def is_table_array(v: object) -> bool:
        return isinstance(v, list) and bool(v) and isinstance(v[0], dict)

    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict) and not is_table_array(v)]

    def table(prefix: str, value: dict) -> None:
        scal = [f"{k} = {_toml_value(v)}" for k, v in value.items() if not isinstance(v, dict)]
        if scal:
            lines.extend(["", f"[{prefix}]", *scal])
        for k, v in value.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}", v)

    for key, value in data.items():
        if is_table_array(value):
            for item in value:
                lines.extend(["", f"[[{key}]]", *[f"{k} = {_toml_value(v)}" for k, v in item.items()]])
        elif isinstance(value, dict):
            table(key, value)
    return "\n".join(lines) + "\n"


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
    with pytest.raises(ConfigError, match=r"settings\.fusion\.depth_weight: expected a number >= 0\.0, got -1"):
        load_procedure(overrides=["settings.fusion.depth_weight=-1"])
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
