"""``asmcheck onboard`` and ``asmcheck tune``: from guided recordings of a new product to a working check."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

import typer

from asmcheck.commands.options import ProcedureOpt, StageMode, sessions_option
from recorder.errors import AsmcheckError

SIMILARITY_MODEL = Path(__file__).resolve().parents[1] / "models" / "similarity"  # the shipped similarity model (asmcheck.demo's)

BudgetOpt = Annotated[
    str | None,
    typer.Option(
        "--budget",
        help="Time budget, e.g. 30m, 1h, 900s. The tuning ends within it (onboard: within 60% of what the stage training leaves of it): "
        "its trials stop while one more and the best trial's settings put back after them still fit (default: none).",
        show_default=False,
    ),
]
TrialsOpt = Annotated[int, typer.Option("--trials", min=1, help="Optuna trials of the study in all (a resumed study runs those still missing).")]


def parse_budget(text: str | None) -> float | None:
    """``"30m"`` -> 1800.0 seconds (units s, m, h; a bare number: seconds)."""
    if text is None:
        return None
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([smh]?)\s*", text)
    if not m or float(m.group(1)) <= 0:
        raise AsmcheckError(None, f"--budget {text!r}: expected a positive time such as 30m, 1h or 900s")
    return float(m.group(1)) * {"": 1, "s": 1, "m": 60, "h": 3600}[m.group(2)]


def onboard(
    sessions: Annotated[list[Path], sessions_option("Guided, correct recordings of the product (5 to 20), in recording order.")],
    out: Annotated[Path, typer.Option("--out", help="STATION folder: models, templates, tuning study, procedure.toml, report.md.")],
    procedure: ProcedureOpt = None,
    budget: BudgetOpt = None,
    trials: TrialsOpt = 20,
    mode: Annotated[StageMode, typer.Option(help="Stage models: single (one classifier, the quicker) or group (one per stage).")] = StageMode.single,
    epochs: Annotated[int | None, typer.Option(help="Stage model training epochs (default: train stages' for the mode).", show_default=False)] = None,
    imgsz: Annotated[int, typer.Option(help="Square input size of the stage models' fixture crops, px.")] = 128,
    stride: Annotated[int, typer.Option(help="Train the stage models on every n-th frame of each view.")] = 3,
    similarity: Annotated[Path, typer.Option(help="Similarity model folder (default: the shipped one, trained on hand motion, product-independent).")] = (
        SIMILARITY_MODEL
    ),
    weights: Annotated[
        Path | None,
        typer.Option(
            help="Start the stage models from this state dict (.safetensors, or a .pt of tensors only), e.g. the shipped "
            "asmcheck/models/stages/model_0.pt: fewer epochs reach the same accuracy. Default: ultralytics' untrained yaml.",
            show_default=False,
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Training and tuning seed.")] = 0,
) -> None:
    """From guided, correct recordings to a working check: stage models, tuned settings, template and thresholds, STATION/procedure.toml.

    Phases (each resumes when run again with the same options): stages (train), tune (optuna on held-out recordings),
    report (tuned against the procedure's own settings on recordings used neither to train nor to tune), templates
    (the training recordings analysed and registered, thresholds from their leave-one-out similarities) and procedure
    (STATION/procedure.toml and STATION/report.md). Then `asmcheck analyze SESSION -p STATION/procedure.toml`.
    """
    from analysis.onboard.station import OnboardOptions
    from analysis.onboard.station import onboard as run_onboard

    options = OnboardOptions(
        mode.value, epochs, imgsz, stride, trials, parse_budget(budget), seed, str(similarity.resolve()), "" if weights is None else str(weights.resolve())
    )
    state = run_onboard(sessions, out, procedure, options, say=typer.echo)
    typer.echo(f"wrote {state['phases']['procedure']['procedure']}; what was chosen and why: {out / 'report.md'}")


def tune(
    sessions: Annotated[list[Path], sessions_option("Labelled recordings to tune on (stage_labels.csv, or the guided recording's derived labels).")],
    models: Annotated[Path, typer.Option("--models", help="Stage model folder (from `asmcheck train stages`).")],
    study: Annotated[Path, typer.Option("--study", help="SQLite file of the optuna study (an existing one resumes).")] = Path("tuning.sqlite3"),
    procedure: ProcedureOpt = None,
    trials: TrialsOpt = 20,
    budget: BudgetOpt = None,
    seed: Annotated[int, typer.Option(help="Seed of optuna's TPE sampler.")] = 0,
) -> None:
    """Tune MediaPipe's confidences, lambda, the smoothing window, N_stable, the consensus rule and the stage decimation.

    Scores each trial by the stage timeline accuracy against the labels and the 3D hand coverage while actions are
    recorded; the first trial is the procedure's own settings. Each setting the best trial changed goes back to the
    procedure's own value where that does not lower the objective. Prints the chosen values as --set lines.
    """
    from analysis.onboard.tuning import overrides
    from analysis.onboard.tuning import tune as run_tune
    from recorder.config import load_procedure
    from recorder.session import open_session

    proc = load_procedure(procedure) if procedure is not None else open_session(sessions[0]).procedure(())
    result = run_tune(sessions, proc, procedure, models, study, trials, parse_budget(budget), seed, say=typer.echo)
    d = result["defaults"]
    typer.echo(f"procedure's own: objective {d['objective']:.4f} (timeline accuracy {d['timeline_accuracy']:.4f}, hand coverage {d['hand_coverage']:.4f})")
    b = result["best_trial"]
    back = [k for k, t in result["put_back"].items() if t["put_back"]]
    untried = [k for k, t in result["put_back"].items() if t["objective_with_own"] is None]
    study_at = f"study {result['study']['name']!r} in {result['study']['storage']}"
    typer.echo(f"best of {result['trials']} trials: number {b['number']}, objective {b['objective']:.4f}; {study_at}")
    typer.echo(
        f"chosen: objective {result['objective']:.4f} (timeline accuracy {result['timeline_accuracy']:.4f}, hand coverage {result['hand_coverage']:.4f}), "
        f"with the procedure's own value put back for {', '.join(back) or 'no setting'} (no loss on the tuning sessions)"
    )
    if untried:
        typer.echo(f"kept without a comparison with the procedure's own value (the budget ran out): {', '.join(untried)}")
    for line in overrides(result["values"]):
        typer.echo(f"  --set {line}")
