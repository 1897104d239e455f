"""``asmcheck eval``: trained models measured on held-out sessions or motion data."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from asmcheck.commands.options import (
    ConfigOpt,
    DataOpt,
    EpochsOpt,
    ForceOpt,
    ManyValuesCommand,
    ProcedureOpt,
    Protocol,
    SeedOpt,
    SessionArg,
    SetOpt,
    SimilarityConfig,
    load_motions,
    models_option,
    refuse_overwrite,
    sessions_option,
    similarity_config,
)
from asmcheck.commands.progress import progress_bar
from recorder.errors import AsmcheckError

app = typer.Typer(help="Evaluate trained models on held-out sessions.", no_args_is_help=True)


@app.command("stages", cls=ManyValuesCommand)
def eval_stages(
    models: Annotated[list[Path], models_option("Folders written by `asmcheck train stages`, compared side by side.")],
    sessions: Annotated[list[Path], sessions_option("Held-out simulated sessions (not used for training).")],
    procedure: ProcedureOpt = None,
    settings: SetOpt = None,
) -> None:
    """Per-stage precision and recall, confusion, timeline accuracy and transition delays on held-out sessions.

    Given group and single models together (several of each: trained with different seeds), it ends
    with the two modes set against each other: each model's macro recall and adjacent-stage
    confusion, how many (group, single) pairs the group wins, and a 95% interval of the difference
    of the modes' means that draws sessions and models again.
    """
    from analysis.stages.evaluation import compare_modes, comparison_lines, eval_lines, evaluate_session, summarise, view_confusions
    from analysis.stages.models import StageModels
    from recorder.config import load_procedure

    proc = load_procedure(procedure, settings or ())
    confusions: dict[str, list] = {"group": [], "single": []}  # per model: (sessions, n, n) arrays
    for folder in models:
        sm = StageModels(folder)
        results = []
        with progress_bar(f"eval {folder.name}") as bar:
            task = bar.add_task("eval", total=len(sessions))
            for s in sessions:
                results.append(evaluate_session(sm, s, proc, proc.settings.stages))
                bar.advance(task)
        for line in eval_lines(f"{folder} ({sm.mode})", summarise(results, len(proc.stages))):
            typer.echo(line)
        confusions[sm.mode].append(view_confusions(results, len(proc.stages)))
    if confusions["group"] and confusions["single"]:
        for line in comparison_lines(compare_modes(confusions["group"], confusions["single"])):
            typer.echo(line)


@app.command("score", cls=ManyValuesCommand)
def eval_score(
    sessions: Annotated[list[Path], sessions_option("Analysed simulated sessions, correct and wrong-motion ones (their truth labels the actions).")],
    model: Annotated[Path | None, typer.Option(help="Similarity model (default: settings.score.model).", show_default=False)] = None,
    procedure: ProcedureOpt = None,
    settings: SetOpt = None,
) -> None:
    """The labelled threshold beside the template's thresholds from good repetitions only.

    Scores every action against the template and prints the one threshold that best separates correct from
    wrong-motion actions (for stations with labelled wrong examples: set it with --set settings.score.threshold=T
    or in the procedure), and, side by side, the accuracy, false-alarm rate and detection rate of both it and the
    template's thresholds (settings.score.threshold unset) on these actions.
    """
    from analysis.similarity.model import load_model
    from analysis.verdict.score import calibrate_threshold
    from analysis.verdict.templates import load_template, template_dir
    from recorder.config import load_procedure

    proc = load_procedure(procedure, settings or ())
    template = load_template(proc)
    if template is None:
        raise AsmcheckError(template_dir(proc), f"no template registered for {proc.name!r} (asmcheck template add S1 S2 S3)")
    folder = model or (Path(proc.settings.score.model) if proc.settings.score.model else None)
    if folder is None:
        raise AsmcheckError(None, "give --model DIR or set settings.score.model")
    result = calibrate_threshold(sessions, proc, template, load_model(folder), folder)
    typer.echo("| session | action | similarity | template threshold | truth |")
    typer.echo("|---|---|---|---|---|")
    for r in result["rows"]:
        sim = "-" if r["similarity"] is None else f"{r['similarity']:.3f}"
        th = "-" if r["threshold"] is None else f"{r['threshold']:.4g}"
        typer.echo(f"| {r['session']} | {r['action']} {r['name']} | {sim} | {th} | {'correct' if r['correct'] else 'wrong motion'} |")
    m = result["metrics"]
    n = sum(r["scored"] for r in result["rows"])
    typer.echo(f"threshold: {result['threshold']:.4g}  (labelled: accuracy {m['accuracy']:.3f}, ROC-AUC {m['auc']:.3f} over {n} scored actions)")
    typer.echo(
        f"template thresholds ({result['template_source']['source']}): " + ", ".join(f"action {a} {t:.4g}" for a, t in result["template_thresholds"].items())
    )
    typer.echo(f"  {'threshold':<40} {'accuracy':>8} {'false alarms':>12} {'detected':>8}")
    for name, key in (("labelled (one for every action)", "labelled"), ("from good repetitions", "template")):
        r = result[key]
        typer.echo(f"  {name:<40} {r['accuracy']:8.3f} {r['false_alarm_rate']:12.3f} {r['detection_rate']:8.3f}")


@app.command("verdicts", cls=ManyValuesCommand)
def eval_verdicts(
    sessions: Annotated[list[Path], sessions_option("Analysed simulated sessions, or folders of them (e.g. from `asmcheck simulate suite`).")],
    json_out: Annotated[bool, typer.Option("--json", help="Print the figures as JSON instead of text.")] = False,
    procedure: ProcedureOpt = None,
    settings: SetOpt = None,
) -> None:
    """Verdicts against the simulator's truth: first line `verdict accuracy: 0.xxx`.

    Prints the session confusion (truth PASS/FAIL against the verdict), per deviation mode the share detected with a
    reason its truth explains, false alarms per correct action and per correct session, the precision of reasons
    (reasons the truth explains / all reasons), the similarity histogram of correct and wrong-motion actions, and every
    wrong verdict with its reasons. Analyse the sessions first (`asmcheck analyze DIR --jobs N`).
    """
    import json

    from analysis.verdict.evaluation import evaluate_suite, summary_lines
    from recorder.config import load_procedure

    proc = load_procedure(procedure, settings or ())
    result = evaluate_suite(sessions, len(proc.actions))
    if json_out:
        typer.echo(json.dumps(result, indent=2))
        return
    for line in summary_lines(result):
        typer.echo(line)


@app.command("similarity")
def eval_similarity(
    data: DataOpt,
    model: Annotated[
        Path | None, typer.Option(help="A folder written by `asmcheck train similarity` (evaluated on --data at its own threshold).", show_default=False)
    ] = None,
    protocol: Annotated[
        Protocol | None,
        typer.Option(
            help="Without --model, train and test: a (the thesis's random pairs, 80/20 after pairing; comparable with the thesis), b "
            "(subject-disjoint: how well it carries over to new operators) or loso (b with each subject held out in turn: mean and worst).",
            show_default=False,
        ),
    ] = None,
    test_subjects: Annotated[str, typer.Option(help="Protocol b: comma-separated test subjects.")] = "Subject_4",
    frames: Annotated[str | None, typer.Option(help="Protocol a: only sequences of MIN-MAX frames (the thesis: 70-130).", show_default=False)] = None,
    pairs: Annotated[int, typer.Option(help="Balanced test pairs (protocol b and --model).")] = 1000,
    seed: SeedOpt = 0,
    config: ConfigOpt = SimilarityConfig.default,
    epochs: EpochsOpt = None,
) -> None:
    """Pair accuracy, ROC-AUC and F1 (threshold from validation data only), with a DTW baseline on the same pairs; first line `accuracy: 0.xxx`."""
    from analysis.similarity.evaluation import evaluate_saved, protocol_a, protocol_b, protocol_loso, table_lines
    from analysis.similarity.model import THESIS_CONFIG, load_model

    motions = load_motions(data)
    if model is not None:
        m = load_model(model)
        result = evaluate_saved(m, motions, pairs, seed, m.meta.get("dtw_threshold"))
    elif protocol is Protocol.b:
        subjects = [s.strip() for s in test_subjects.split(",") if s.strip()]
        missing = set(subjects) - {mo.subject for mo in motions}
        if missing:
            raise AsmcheckError(None, f"--test-subjects: {', '.join(sorted(missing))} not in the data")
        thesis = THESIS_CONFIG if epochs is None else similarity_config(SimilarityConfig.thesis, epochs)
        with progress_bar("train") as bar:
            tasks: dict[str, object] = {}

            def show(name: str, done: int, total: int) -> None:
                if name not in tasks:
                    tasks[name] = bar.add_task(f"train {name}", total=total)
                bar.update(tasks[name], completed=done)

            result = protocol_b(motions, subjects, pairs, seed, similarity_config(config, epochs), thesis, progress=show)
    elif protocol is Protocol.loso:
        with progress_bar("train") as bar:
            task = bar.add_task("train", total=None)
            result = protocol_loso(
                motions, pairs, seed, similarity_config(config, epochs),
                progress=lambda subject, e, n: bar.update(task, completed=e, total=n, description=f"held out {subject}"),
            )  # fmt: skip
    elif protocol is Protocol.a:
        rng = _frame_range(frames)
        with progress_bar("train") as bar:
            task = bar.add_task("train", total=None)
            result = protocol_a(
                motions, seed, similarity_config(config, epochs), rng, progress=lambda name, e, n: bar.update(task, completed=e, total=n),
                label="thesis config" if config is SimilarityConfig.thesis else "asmcheck default",
            )  # fmt: skip
    else:
        raise AsmcheckError(None, "give --model DIR, or --protocol a or b")
    for line in table_lines(result):
        typer.echo(line)


def _frame_range(frames: str | None) -> tuple[int, int] | None:
    """``--frames MIN-MAX`` as (MIN, MAX), or None when not given."""
    if frames is None:
        return None
    try:
        lo, hi = (int(v) for v in frames.split("-"))
    except ValueError:
        raise AsmcheckError(None, f"--frames {frames!r}: expected MIN-MAX, e.g. 70-130") from None
    return lo, hi


@app.command("keypoints")
def eval_keypoints(
    session: SessionArg,
    truth: Annotated[Path, typer.Option(help="Truth .npy: (T, 21, 3) metres in the world frame, NaN where unlabelled; row i = frame i of the world camera.")],
    cross_fit: Annotated[
        int,
        typer.Option(
            help="Also score with a per-joint landmark-to-joint correction, K-fold: each of K blocks of frames corrected by a fit on the others (0: off).",
            min=0,
        ),
    ] = 0,
    save_correction: Annotated[
        Path | None,
        typer.Option(help="Write the correction fitted on every labelled frame (JSON for settings.fusion.joint_correction).", show_default=False),
    ] = None,
    force: ForceOpt = False,
) -> None:
    """An analysed SESSION's 3D hand joints against a real truth: MPJPE median, p95 and mean (mm) overall and per joint,
    the share of labelled frames with a fused hand, PCK at 20 and 50 mm, for the fused and the smoothed joints and for
    plain multi-view DLT of the same 2D keypoints (the baseline)."""
    from analysis.hands.keypoint_eval import evaluate_session, report_lines

    if cross_fit == 1:
        raise AsmcheckError(None, "--cross-fit 1 would report on the frames it fitted: give 2 or more (or 0)")
    if save_correction is not None:
        refuse_overwrite(save_correction, force)
    for line in report_lines(evaluate_session(session, truth, cross_fit, save_correction)):
        typer.echo(line)
    if save_correction is not None:
        typer.echo(f"wrote {save_correction} (fitted on every labelled frame: report its effect on other sequences only)")
