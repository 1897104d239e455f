"""The command line's shared vocabulary: options and arguments used by several commands, the fixed
choices (as ``Enum`` s that typer checks: a value outside them is a usage error, exit code 2), the
two parsing rules that commands share (several values after one flag; a group's default command),
and what the shared options mean (``--force``, ``--data``, ``--config``).

A choice reaches the library as its string (``choice.value``), converted at the call.
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from typer.core import TyperCommand, TyperGroup
from typer.models import OptionInfo

from recorder.errors import AsmcheckError

# --- choices ---------------------------------------------------------------------------------


class DepthGeometry(Enum):
    """Where a depth image's pixels are: aligned to its camera's colour pixels, or in the rig's depth camera of it."""

    registered = "registered"
    depth_camera = "depth_camera"


class StageMode(Enum):
    """How the stage models split the stages: one model per stage over its neighbours, or one model."""

    group = "group"
    single = "single"


class StageTask(Enum):
    """What a stage model looks at: fixture crops (classify) or whole frames with a box (detect)."""

    classify = "classify"
    detect = "detect"


class CellImages(Enum):
    """What one cell of a group learns from."""

    all = "all"
    neighbours = "neighbours"


class Deviation(Enum):
    """A simulated operator's deviation from the procedure."""

    none = "none"
    skip_stage = "skip-stage"
    swap_order = "swap-order"
    wrong_motion = "wrong-motion"
    incomplete = "incomplete"
    rework = "rework"


class DistortionModel(Enum):
    """OpenCV's lens distortion model."""

    standard = "standard"
    rational = "rational"
    radial = "radial"


class ImportFormat(Enum):
    """Calibration formats a rig is read from."""

    anipose = "anipose"
    caliscope = "caliscope"
    opencv = "opencv"
    dat = "dat"


class ExportFormat(Enum):
    """Calibration formats a rig is written to."""

    anipose = "anipose"
    caliscope = "caliscope"
    opencv = "opencv"


class SimilarityConfig(Enum):
    """The similarity model's configuration."""

    default = "default"
    thesis = "thesis"


class Executor(Enum):
    """Where the sessions of a folder are analysed: processes on this computer, or tasks on a Ray cluster."""

    processes = "processes"
    ray = "ray"


class Protocol(Enum):
    """How similarity pairs are split into training and test data."""

    a = "a"
    b = "b"
    loso = "loso"


# --- options and arguments shared by several commands ------------------------------------------

SessionArg = Annotated[Path, typer.Argument(help="SESSION folder (as written by `asmcheck record` or `asmcheck simulate`).", show_default=False)]
NewSessionArg = Annotated[Path, typer.Argument(help="New SESSION folder to write (must not exist or be empty).", show_default=False)]
ProcedureOpt = Annotated[
    Path | None,
    typer.Option(
        "--procedure",
        "-p",
        help="Procedure TOML file: the product's stages, actions and settings (default: the session's own, or the packaged default).",
        show_default=False,
    ),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="Override one setting for this run, KEY=VALUE in TOML syntax, e.g. settings.fusion.depth_weight=0.3 (repeatable); "
        "`asmcheck info` lists the settings.",
        show_default=False,
    ),
]
ForceOpt = Annotated[bool, typer.Option("--force", help="Replace an existing output file (otherwise nothing is overwritten).")]
RigOpt = Annotated[
    Path | None,
    typer.Option("--rig", help="Rig calibration JSON, e.g. from `asmcheck calibrate` (default: the packaged default rig).", show_default=False),
]
PatternOpt = Annotated[str, typer.Option(help="Inner corners of the chessboard, COLSxROWS (9x6: a board of 10 x 7 squares).")]
SquareOpt = Annotated[float, typer.Option(help="Edge of one chessboard square, mm.")]


class Device(Enum):
    """Where the torch models run (settings.compute.device)."""

    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


DeviceOpt = Annotated[
    Device | None,
    typer.Option(
        help="Torch device of the stage models, the similarity model and training: auto (an NVIDIA GPU where torch sees one, else the CPU), "
        "cpu or cuda (default: settings.compute.device, auto).",
        show_default=False,
    ),
]


def device_overrides(device: Device | None, settings: list[str] | None) -> list[str]:
    """The ``--set`` overrides with ``--device`` as ``settings.compute.device`` (last, so it wins); ``cuda``
    where torch sees no GPU is refused now, before any step runs."""
    if device is None:
        return list(settings or ())
    from analysis.device import resolve_device

    resolve_device(device.value)
    return [*(settings or ()), f'settings.compute.device="{device.value}"']


def training_device(device: Device | None) -> str:
    """``cpu`` or ``cuda`` for a training command's ``--device`` (default auto; cuda refused where torch sees none)."""
    from analysis.device import resolve_device

    return resolve_device((device or Device.auto).value)


DataOpt = Annotated[
    list[str],
    typer.Option(
        "--data",
        help="Motion data, repeatable: fpha:DIR (FPHA's Hand_pose_annotation_v1, or a folder holding it) or sessions:DIR "
        "(analysed sessions; actions the simulator's truth marks as done with the wrong motion are their own class) or sim:N "
        "(the actions of N simulated operators from the simulator's motion model, nothing rendered).",
    ),
]
SeedOpt = Annotated[int, typer.Option(help="Seed of the pair draws and of training (other seeds show the spread between runs).")]
_CONFIG_HELP = "default (asmcheck's, chosen by measurement) or thesis (d_model 128, 8 heads, 100 frames, no augmentation)."
ConfigOpt = Annotated[SimilarityConfig, typer.Option("--config", help=_CONFIG_HELP)]
OptionalConfigOpt = Annotated[SimilarityConfig | None, typer.Option("--config", help=_CONFIG_HELP, show_default=False)]
EpochsOpt = Annotated[int | None, typer.Option(min=1, help="Training epochs (default: the configuration's).", show_default=False)]

# --- several values after one flag -------------------------------------------------------------

SPREAD_FLAGS = ("--sessions", "--models")
_SEVERAL = "Several: {flag} A B C, or {flag} A {flag} B."


def sessions_option(help: str) -> OptionInfo:
    """``--sessions``: one or more paths, after one flag or after each (commands with :class:`ManyValuesCommand`)."""
    return typer.Option("--sessions", help=f"{help} {_SEVERAL.format(flag='--sessions')}", show_default=False)


def models_option(help: str) -> OptionInfo:
    """``--models``: one or more model folders, after one flag or after each (commands with :class:`ManyValuesCommand`)."""
    return typer.Option("--models", help=f"{help} {_SEVERAL.format(flag='--models')}", show_default=False)


def spread_values(args: Sequence[str], flags: Sequence[str] = SPREAD_FLAGS) -> list[str]:
    """The command line with every extra value after one of ``flags`` given its own flag.

    ``--sessions A B --val 2`` becomes ``--sessions A --sessions B --val 2``; a value ends at the
    next token starting with ``-``; everything after ``--`` is left as it is.
    """
    out: list[str] = []
    flag: str | None = None  # the spreading flag whose values follow
    waiting = False  # the flag itself still waits for its first value
    for i, arg in enumerate(args):
        if arg == "--":
            return [*out, *args[i:]]
        if arg.startswith("-"):
            name, has_value, _ = arg.partition("=")
            flag = name if name in flags else None
            waiting = flag is not None and not has_value
            out.append(arg)
        elif flag is not None and not waiting:
            out += [flag, arg]
        else:
            waiting = False
            out.append(arg)
    return out


class ManyValuesCommand(TyperCommand):
    """A command whose ``--sessions`` and ``--models`` take several values after one flag, or one after each flag."""

    def parse_args(self, ctx, args: list[str]) -> list[str]:
        return super().parse_args(ctx, spread_values(args))


def defaults_to(command: str) -> type[TyperGroup]:
    """A command group where ``GROUP ARGS...`` means ``GROUP <command> ARGS...`` unless ARGS names a subcommand."""

    class _Group(TyperGroup):
        def parse_args(self, ctx, args: list[str]) -> list[str]:
            if args and args[0] not in self.commands and args[0] not in ("--help", "-h"):
                args = [command, *args]
            return super().parse_args(ctx, args)

    return _Group


def refuse_overwrite(path: Path, force: bool) -> None:
    """What ``--force`` guards: an existing ``path`` is an error unless ``force``."""
    if path.exists() and not force:
        raise AsmcheckError(path, "already exists; pass --force to replace it (nothing was overwritten)")


def check_writable(path: Path) -> None:
    """Whether a file can be written at ``path``, tried before long work: its folder is made (as the
    write would) and a hidden probe file created and removed there; an ``OSError`` becomes one line."""
    import tempfile

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.name}.", suffix=".probe"):
            pass
    except OSError as exc:
        raise AsmcheckError(path, f"cannot be written ({exc.strerror or exc})") from None


def load_motions(specs: Sequence[str]) -> list:
    """The motions ``--data`` names, every spec's in order."""
    from analysis.verdict.motion_sources import load_data

    return [m for spec in specs for m in load_data(spec)]


def similarity_config(config: SimilarityConfig, epochs: int | None):
    """The model configuration ``--config`` names, with ``--epochs`` where given."""
    from analysis.similarity.evaluation import with_epochs
    from analysis.similarity.model import THESIS_CONFIG, ModelConfig

    return with_epochs(ModelConfig() if config is SimilarityConfig.default else THESIS_CONFIG, epochs)
