"""The typed procedure configuration: stages, actions, work areas, templates and every setting.

A procedure is a TOML file (the packaged default is ``recorder/default_procedure.toml``). It is
parsed into frozen dataclasses; validation names the bad key, the expected type or range and the
file. Command-line overrides (``--set settings.fusion.depth_weight=0.3``) are applied to the
parsed TOML before validation, so they are checked the same way (a problem one brings names it).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import sys
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import tomli_w

from recorder.errors import ConfigError
from recorder.file_reading import read_text
from recorder.parts import Part, part_problem
from recorder.renamed_settings import upgrade_renamed, upgrade_renamed_override

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

PROCEDURE_SCHEMA_VERSION = 1


def _setting(default: Any, help: str, *, min: float | None = None, max: float | None = None, min_exclusive: bool = False) -> Any:
    """A dataclass field with a help text and an optional numeric range."""
    return field(default=default, metadata={"help": help, "min": min, "max": max, "min_exclusive": min_exclusive})


# --- settings --------------------------------------------------------------------------------


@dataclass(frozen=True)
class SyncSettings:
    """How frames of different streams are grouped into frame sets."""

    tolerance_periods: float = _setting(
        0.5, "largest accepted offset from a frame set's reference time, in reference frame periods", min=0.0, max=1.0, min_exclusive=True
    )
    reference: str = _setting("", "stream whose frames define the frame sets; empty: the stream with the lowest frame rate")


@dataclass(frozen=True)
class KeypointSettings:
    """MediaPipe hand landmarker settings (thesis 3.1.3)."""

    detection_confidence: float = _setting(0.9, "minimum hand detection confidence (thesis: 0.9)", min=0.0, max=1.0)
    max_hands: int = _setting(1, "number of hands MediaPipe looks for (thesis: 1)", min=1, max=4)
    presence_confidence: float = _setting(0.5, "minimum hand presence score of the landmark model (MediaPipe's default: 0.5)", min=0.0, max=1.0)
    tracking_confidence: float = _setting(0.5, "minimum score to keep tracking a hand instead of detecting it again (MediaPipe default 0.5)", min=0.0, max=1.0)
    decode_width: int = _setting(
        960,
        "decode each Motion-JPEG view for the hand landmarker at the smallest JPEG reduced size (1/2, 1/4, 1/8) still at least this wide (px); 0: full size",
        min=0,
    )


@dataclass(frozen=True)
class DepthSettings:
    """Kinect depth lookup at 2D keypoints (thesis 3.1.3)."""

    radius_px: int = _setting(2, "half size of the neighbourhood whose valid pixels' median is the depth (px)", min=0, max=10)
    surface_offset_mm: float = _setting(8.0, "skin surface to joint centre, added to the measured depth (mm)", min=0.0, max=30.0)


@dataclass(frozen=True)
class FusionSettings:
    """Multi-view + depth fusion of 3D keypoints (thesis 3.1.2)."""

    depth_weight: float = _setting(0.2, "weight lambda of the Kinect depth residual in mm against pixels (thesis: 0.2)", min=0.0)
    outlier_px: float = _setting(15.0, "drop a view whose reprojection error exceeds this while 2 views remain (px)", min=0.0, min_exclusive=True)
    disagree_px: float = _setting(25.0, "reject a point whose remaining views still miss it by more than this (px)", min=0.0, min_exclusive=True)
    bone_weight: float = _setting(0.3, "bone-length prior: px of reprojection error that 1% of a bone's length off its session median costs (0: off)", min=0.0)
    joint_correction: str = _setting(
        "",
        "per-joint landmark-to-joint correction (JSON from `asmcheck eval keypoints --save-correction`; relative paths: to the working directory); empty: none",
    )


@dataclass(frozen=True)
class SmoothingSettings:
    """Temporal smoothing of 3D keypoints (thesis 3.1.4)."""

    window: int = _setting(5, "window size W in frame sets (thesis: 5)", min=1)
    method: Literal["trailing-mean", "savgol", "none"] = _setting(
        "savgol",
        "savgol (default): a centred Savitzky-Golay filter of order 2 over 2W-1 frame sets; trailing-mean: the mean of the last W frame sets (thesis); none",
    )
    max_gap: int = _setting(5, "gaps up to this many frame sets are bridged by the smoother; longer ones stay NaN", min=0)


@dataclass(frozen=True)
class StageSettings:
    """Multi-view sliding YOLO group state logic (thesis 3.2.4)."""

    n_stable: int = _setting(10, "frame sets of a non-central consensus before a transition (thesis: 10)", min=1)
    tolerance: int = _setting(
        1,
        "frame sets in a row that may interrupt a stable run (no consensus, or another one) without breaking it; not counted "
        "(default 1, by measurement: one misread frame set no longer restarts the run; thesis: 0, a run of consecutive frame sets)",
        min=0,
    )
    end_share: float = _setting(
        0.8,
        "offline, a stable run still open when the recording ends (stopped within n_stable frame sets of a stage change) confirms its stage "
        "there once it has shown it in this share of n_stable frame sets, the last one included (default 0.8, by measurement); 1: a full run "
        "only, as live",
        min=0.0,
        max=1.0,
        min_exclusive=True,
    )
    consensus: Literal["all", "majority", "mean"] = _setting(
        "mean",
        "how the views' stages make one: mean (default, by measurement), the stage read from the views' mean probabilities, so one confident "
        "view outweighs two hesitant ones; majority, more than half of the views agree (one occluded view no longer blocks a transition, "
        "and one view that is confidently wrong, e.g. a hand over the part, cannot outvote two: for models whose confidence is poorly calibrated); "
        "all, every view agrees (thesis)",
    )
    models: str = _setting("", "folder written by `asmcheck train stages` (relative paths: to the working directory); empty: no stage step")
    every: int = _setting(
        1, "run the stage models on every n-th frame set (a frame set in between takes the nearest one's prediction); default: every one", min=1
    )
    combine: Literal["neighbours", "active"] = _setting(
        "neighbours",
        "group: how a view's stage is read at active stage k: neighbours (default, by measurement) asks whether part k+1 is placed of the cells "
        "k and k+1 together and whether part k came out of the cells k-1 and k; active: the active cell alone (thesis)",
    )
    tta: Literal["flip", "none"] = _setting(
        "flip",
        "test-time augmentation: flip (default, by measurement), each view's model input (its fixture crop; detect: the frame) is classified "
        "as it is and mirrored left-right and the two probabilities are averaged (the models learn from mirrored inputs too; twice the "
        "inference); none: once, as it is (thesis)",
    )
    onset: Literal["soft", "run"] = _setting(
        "soft",
        "offline dating of a confirmed transition: soft (default, by measurement) at the change point of the views' probabilities of the new "
        "stage since the previous transition; run: at the first frame set of the stable run, as the live view sees it (thesis)",
    )


@dataclass(frozen=True)
class ScoreSettings:
    """Per-action similarity to the standard template (thesis 3.3, 5.3)."""

    model: str = _setting("", "folder written by `asmcheck train similarity` (relative paths: to the working directory); empty: no score step")
    threshold: float | None = _setting(
        None,
        "one fixed threshold for every action, e.g. chosen on labelled sessions by `asmcheck eval score`; unset: the threshold "
        "from the template's good repetitions (settings.score.false_alarm_rate)",
        min=0.0,
        max=1.0,
    )
    false_alarm_rate: float = _setting(
        0.01, "share of correct actions a template's leave-one-out threshold may fail (with thresholds from good repetitions)", min=0.0, max=0.5,
        min_exclusive=True,
    )  # fmt: skip
    combine: Literal["median", "max"] = _setting("median", "an action's similarity to a template of several repetitions: their median, or the best (max)")
    min_hand_share: float = _setting(
        0.3,
        "an action is scored only if the hand was fused in at least this share of its frame sets, and only against the template repetitions "
        "that have the hand at the same times for at least this share of the action",
        min=0.0,
        max=1.0,
    )
    duration_bound: float = _setting(
        0.75,
        "an action fails as done too quickly when it took less than this share of the template's time at the operator's pace (the session's "
        "median over its actions), or less than the lower bound the template's good repetitions give at settings.score.false_alarm_rate; 0: no duration check",
        min=0.0,
        max=1.0,
    )


@dataclass(frozen=True)
class ReviewSettings:
    """What the Rerun review recording (``analysis/review.rrd``) holds."""

    video: Literal["h264", "jpeg"] = _setting("h264", "camera streams as H.264 video (every frame, small) or JPEG frames (decimated)")
    crf: int = _setting(30, "H.264 constant rate factor (lower: better and larger)", min=0, max=51)
    jpeg_every: int = _setting(3, "with video = jpeg: log every n-th frame set", min=1)
    jpeg_quality: int = _setting(75, "with video = jpeg: JPEG quality", min=1, max=100)
    depth_every: int = _setting(30, "log the Kinect depth as a point cloud every n-th frame set; 0: not at all", min=0)
    depth_scale: int = _setting(4, "downscale the logged depth by this factor", min=1, max=16)
    width: int = _setting(
        960, "camera videos at the smallest JPEG reduced size (1/2, 1/4, 1/8) of each stream still at least this wide (px); 0: full size", min=0
    )
    show_truth: bool = _setting(False, "show a session's truth (the true hand and stage) in the default blueprint; false: hidden, one click away")


@dataclass(frozen=True)
class ComputeSettings:
    """Where the torch models run (the stage models, the similarity model, training)."""

    device: Literal["auto", "cpu", "cuda"] = _setting(
        "auto", "torch device: auto (an NVIDIA GPU where torch sees one, else the CPU), cpu, or cuda (an error where none is available)"
    )


@dataclass(frozen=True)
class Settings:
    """Every tunable setting, grouped by analysis step."""

    sync: SyncSettings = field(default_factory=SyncSettings)
    keypoints: KeypointSettings = field(default_factory=KeypointSettings)
    depth: DepthSettings = field(default_factory=DepthSettings)
    fusion: FusionSettings = field(default_factory=FusionSettings)
    smoothing: SmoothingSettings = field(default_factory=SmoothingSettings)
    stages: StageSettings = field(default_factory=StageSettings)
    score: ScoreSettings = field(default_factory=ScoreSettings)
    review: ReviewSettings = field(default_factory=ReviewSettings)
    compute: ComputeSettings = field(default_factory=ComputeSettings)


# --- the procedure ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Stage:
    """One assembly stage (a state of the workpiece)."""

    id: int = _setting(None, "stage number, 1..N in order", min=1)
    name: str = _setting(None, "short name")
    description: str = _setting("", "what the workpiece looks like at this stage")


@dataclass(frozen=True)
class WorkArea:
    """A box on the table, world frame, metres (a part bin or the fixture)."""

    id: int = _setting(None, "area number", min=0)
    name: str = _setting(None, "short name")
    center_m: tuple[float, float, float] = _setting(None, "box centre, world frame, metres")
    size_m: tuple[float, float, float] = _setting(None, "box edge lengths, metres")


@dataclass(frozen=True)
class Action:
    """The work that takes the workpiece from one stage to the next."""

    id: int = _setting(None, "action number, 1..N-1 in order", min=1)
    name: str = _setting(None, "short name")
    from_stage: int = _setting(None, "stage before the action", min=1)
    to_stage: int = _setting(None, "stage after the action", min=1)
    area: int = _setting(None, "work area the part is taken from", min=0)
    motion: Literal["place", "insert", "screw"] = _setting("place", "how the part is joined")
    prompt: str = _setting("", "what the operator is told before the action")
    part: Part | None = field(default=None, metadata={"help": "the part the action adds (recorder.parts; the simulator renders it)"})


@dataclass(frozen=True)
class Templates:
    """Where the standard (correct) executions of the actions are kept."""

    dir: str = _setting("templates", "folder of registered templates (one subfolder per procedure); relative paths: to the working directory")


@dataclass(frozen=True)
class Procedure:
    """A whole assembly procedure with its settings."""

    name: str = _setting(None, "procedure name")
    schema_version: int = _setting(PROCEDURE_SCHEMA_VERSION, "procedure file format version", min=1)
    stages: tuple[Stage, ...] = _setting(None, "the stages, in assembly order")
    actions: tuple[Action, ...] = _setting(None, "the actions between consecutive stages")
    areas: tuple[WorkArea, ...] = _setting(None, "work areas (part bins)")
    fixture: WorkArea | None = field(default=None, metadata={"help": "where the workpiece is assembled"})
    templates: Templates = field(default_factory=Templates, metadata={"help": "template storage"})
    settings: Settings = field(default_factory=Settings, metadata={"help": "every tunable setting"})

    def stage(self, stage_id: int) -> Stage:
        """The stage with this id."""
        for stage in self.stages:
            if stage.id == stage_id:
                return stage
        raise KeyError(stage_id)

    def area(self, area_id: int) -> WorkArea:
        """The work area with this id."""
        for area in self.areas:
            if area.id == area_id:
                return area
        raise KeyError(area_id)


# --- TOML -> dataclasses ---------------------------------------------------------------------


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    if tp is bool:
        return "true or false"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            inner = args[0]
            return "a list of tables" if dataclasses.is_dataclass(inner) else f"a list of {_type_name(inner)[2:]}s"
        return f"a list of {len(args)} numbers"
    if dataclasses.is_dataclass(tp):
        return "a table"
    return str(tp)


def _range_text(meta: Mapping[str, Any]) -> str:
    lo, hi = meta.get("min"), meta.get("max")
    parts = []
    if lo is not None:
        parts.append(f"> {lo}" if meta.get("min_exclusive") else f">= {lo}")
    if hi is not None:
        parts.append(f"<= {hi}")
    return " and ".join(parts)


def _convert(tp: Any, value: Any, key: str, meta: Mapping[str, Any], path: Path) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _convert(args[0], value, key, meta, path)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(path, f"{key}: expected a table, got {value!r}")
        return _build(tp, value, key, path)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(path, f"{key}: expected {_type_name(tp)}, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{key}[{i}]", {}, path) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(path, f"{key}: expected {_type_name(tp)}, got {len(value)} values")
        return tuple(_convert(a, v, f"{key}[{i}]", {}, path) for i, (a, v) in enumerate(zip(args, value)))
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(path, f"{key}: expected {_type_name(tp)}, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, f"{key}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(path, f"{key}: expected a string, got {value!r}")
        return value
    if tp in (int, float):
        ok = (isinstance(value, int) and not isinstance(value, bool)) or (tp is float and isinstance(value, float))
        if not ok:
            raise ConfigError(path, f"{key}: expected {_type_name(tp)}, got {value!r}")
        number = tp(value)
        if tp is float and not math.isfinite(number):
            raise ConfigError(path, f"{key}: expected a finite number, got {value!r}")
        lo, hi = meta.get("min"), meta.get("max")
        too_low = lo is not None and (number <= lo if meta.get("min_exclusive") else number < lo)
        if too_low or (hi is not None and number > hi):
            raise ConfigError(path, f"{key}: expected {_type_name(tp)} {_range_text(meta)}, got {value!r}")
        return number
    raise TypeError(f"unsupported setting type {tp!r} for {key}")


def _build(cls: type, data: Mapping[str, Any], prefix: str, path: Path) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            full = f"{prefix}.{key}" if prefix else key
            close = difflib.get_close_matches(key, list(fields), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f" (expected one of: {', '.join(fields)})"
            raise ConfigError(path, f"unknown key {full!r}{hint}")
    kwargs = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], key, f.metadata, path)
        elif f.default is None and typing.get_origin(hints[name]) not in (typing.Union, types.UnionType):
            raise ConfigError(path, f"missing key {key!r}: {_type_name(hints[name])}, {f.metadata.get('help', '')}".rstrip(", "))
    return cls(**kwargs)


def _check_procedure(proc: Procedure, path: Path) -> None:
    ids = [s.id for s in proc.stages]
    if ids != list(range(1, len(ids) + 1)):
        raise ConfigError(path, f"stages: ids must be 1..{len(ids)} in order, got {ids}")
    if len(ids) < 2:
        raise ConfigError(path, "stages: a procedure needs at least 2 stages")
    area_ids = [a.id for a in proc.areas]
    if len(set(area_ids)) != len(area_ids):
        raise ConfigError(path, f"areas: ids must be unique, got {area_ids}")
    for i, area in enumerate(proc.areas):
        if min(area.size_m) <= 0:
            raise ConfigError(path, f"areas[{i}].size_m: edge lengths must be > 0, got {list(area.size_m)}")
    if len(proc.actions) != len(ids) - 1:
        raise ConfigError(path, f"actions: expected {len(ids) - 1} actions (one between each pair of consecutive stages), got {len(proc.actions)}")
    for i, action in enumerate(proc.actions):
        if action.id != i + 1:
            raise ConfigError(path, f"actions[{i}].id: expected {i + 1}, got {action.id}")
        if (action.from_stage, action.to_stage) != (i + 1, i + 2):
            raise ConfigError(path, f"actions[{i}]: expected from_stage = {i + 1} and to_stage = {i + 2}, got {action.from_stage} -> {action.to_stage}")
        if action.area not in area_ids:
            raise ConfigError(path, f"actions[{i}].area: no work area with id {action.area} (areas: {area_ids})")
    problem = part_problem([a.part for a in proc.actions], [proc.area(a.area).size_m for a in proc.actions])
    if problem:
        raise ConfigError(path, problem)


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``KEY=VALUE`` (VALUE in TOML syntax; bare words are strings) into ``(key, value)``."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(None, f"--set {text!r}: expected KEY=VALUE, e.g. settings.fusion.depth_weight=0.3")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


def _apply_override(data: dict[str, Any], key: str, value: Any) -> None:
    node = data
    parts = key.split(".")
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(None, f"--set {key}: {part!r} is not a table")
        node = child
    node[parts[-1]] = value


def procedure_from_dict(data: Mapping[str, Any], path: str | Path = "<procedure>", overrides: Sequence[str] = ()) -> Procedure:
    """Validate parsed TOML (plus ``KEY=VALUE`` overrides) into a :class:`Procedure`; the first override that brings a problem is named."""
    path = Path(path)
    try:
        return _validated(data, overrides, path)
    except ConfigError as exc:
        if exc.path is None or not overrides:  # a malformed override (named already), or the file alone
            raise
        for k in range(len(overrides)):  # the file alone, then with each override more
            try:
                _validated(data, overrides[:k], path)
            except ConfigError as first:
                raise first if k == 0 else ConfigError(None, f"--set {overrides[k - 1]}: {first.problem}") from None
        raise ConfigError(None, f"--set {overrides[-1]}: {exc.problem}") from None


def _validated(data: Mapping[str, Any], overrides: Sequence[str], path: Path) -> Procedure:
    merged = copy.deepcopy(dict(data))
    upgrade_renamed(merged, path)
    for text in overrides:
        _apply_override(merged, *upgrade_renamed_override(*parse_override(text)))
    proc = _build(Procedure, merged, "", path)
    if proc.schema_version != PROCEDURE_SCHEMA_VERSION:
        raise ConfigError(path, f"schema_version: expected {PROCEDURE_SCHEMA_VERSION}, got {proc.schema_version}")
    _check_procedure(proc, path)
    return proc


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file, raising :class:`ConfigError` that names the file on any problem."""
    path = Path(path)
    text = read_text(path, ConfigError, "procedure file not found")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, f"not valid TOML: {exc}") from None


def load_procedure(path: str | Path | None = None, overrides: Sequence[str] = ()) -> Procedure:
    """Load and validate a procedure file; ``None`` loads the packaged default."""
    path = default_procedure_path() if path is None else Path(path)
    return procedure_from_dict(read_toml(path), path, overrides)


def default_procedure_path() -> Path:
    """Path of the packaged default procedure (6 stages, 5 actions)."""
    return Path(__file__).with_name("default_procedure.toml")


def settings_table(obj: Any = None, prefix: str = "settings") -> list[tuple[str, Any, str]]:
    """Flatten settings into ``(key, value, help)`` rows, e.g. for ``asmcheck info``."""
    obj = Settings() if obj is None else obj
    rows: list[tuple[str, Any, str]] = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        key = f"{prefix}.{f.name}"
        if dataclasses.is_dataclass(value):
            rows.extend(settings_table(value, key))
        else:
            rows.append((key, value, f.metadata.get("help", "")))
    return rows


def _plain(obj: Any) -> Any:
    """A procedure's dataclasses as TOML-ready dicts and lists (unset optional fields left out)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj) if getattr(obj, f.name) is not None}
    if isinstance(obj, (tuple, list)):
        return [_plain(v) for v in obj]
    return obj


def procedure_to_toml(proc: Procedure) -> str:
    """Write a procedure (with every setting, defaults included) as TOML text."""
    return tomli_w.dumps(_plain(proc))
