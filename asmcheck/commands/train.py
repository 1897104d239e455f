"""``asmcheck train``: a new product's stage models and similarity model, from its sessions or motion data."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from asmcheck.commands.options import (
    CellImages,
    DataOpt,
    DeviceOpt,
    EpochsOpt,
    ManyValuesCommand,
    OptionalConfigOpt,
    ProcedureOpt,
    SeedOpt,
    SimilarityConfig,
    StageMode,
    StageTask,
    load_motions,
    sessions_option,
    similarity_config,
    training_device,
)
from asmcheck.commands.progress import progress_bar
from recorder.errors import AsmcheckError

app = typer.Typer(help="Train the models of a new product from its sessions.", no_args_is_help=True)


@app.command("stages", cls=ManyValuesCommand)
def train_stages(
    sessions: Annotated[list[Path], sessions_option("Sessions with stage labels (an engineer's, derived or the simulator's); the last --val validate.")],
    out: Annotated[Path, typer.Option(help="New folder for the models and manifest.json.")],
    mode: Annotated[
        StageMode,
        typer.Option(
            help="group (one model per stage over k-1, k, k+1: the thesis's YOLO group, the steadiest timeline) or single "
            "(one model over every stage: trains in about a third of the time, and is the start for --base-model)."
        ),
    ] = StageMode.group,
    epochs: Annotated[
        int | None,
        typer.Option(
            help="Training epochs per model. Default: 10 for single, 8 for group (its cells see 1.4 times the images; 8 keep it "
            "within 20 minutes on a 2-core x86 CPU).",
            show_default=False,
        ),
    ] = None,
    imgsz: Annotated[int, typer.Option(help="Square input size of the fixture crops, px.")] = 128,
    stride: Annotated[int, typer.Option(help="Use every n-th frame of each view (neighbouring frames are nearly the same image).")] = 3,
    val: Annotated[int, typer.Option("--val", help="How many of the sessions (the last ones) validate.")] = 1,
    weights: Annotated[
        Path | None,
        typer.Option(
            help="Start from this state dict of the task's network (.safetensors, or a .pt of tensors only; nothing is unpickled) "
            "instead of the untrained packaged yaml.",
            show_default=False,
        ),
    ] = None,
    task: Annotated[
        StageTask,
        typer.Option(help="classify (yolov8n-cls on fixture crops, the default, cheapest) or detect (yolov8s on whole frames, the thesis's choice)."),
    ] = StageTask.classify,
    device: DeviceOpt = None,
    cell_epochs: Annotated[int, typer.Option(help="With --base-model: epochs of each cell.")] = 3,
    base_model: Annotated[
        Path | None,
        typer.Option(
            help="Group: start every cell from this trained single model (a folder from --mode single) and train it for --cell-epochs.",
            show_default=False,
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="ultralytics' training seed (weight initialisation and batch order); training is deterministic for one seed.")] = 0,
    cell_images: Annotated[
        CellImages | None,
        typer.Option(
            help="Group: what each cell learns from. all (default): also the other stages' images, as 'before' or 'after' the cell "
            "(subsampled to half of its end stage's count); neighbours: only its stages' images (the thesis).",
            show_default=False,
        ),
    ] = None,
    procedure: ProcedureOpt = None,
) -> None:
    """Train the stage models (offline, from ultralytics' packaged yaml); writes `OUT/model_<id>.pt` and `OUT/manifest.json`.

    Labels come from each session's stage_labels.csv (start_s,end_s,stage; seconds from the first frame) where an engineer wrote
    one, else from the stage_labels.derived.csv a guided recording derived from the operator's confirmations, else from the
    simulator's truth. Sessions are split, never frames: the last --val sessions validate. Every
    --stride-th frame of every stage is used.
    """
    from analysis.stages.training import train_stage_models
    from recorder.config import load_procedure

    bar = progress_bar("train")
    shown: list[int] = []  # the bar's task, once training starts: an input refused before is one line alone

    def show(done: int, total: int) -> None:
        if not shown:
            bar.start()
            shown.append(bar.add_task("train", total=total))
        bar.update(shown[0], completed=done, total=total)

    try:
        manifest = train_stage_models(
            sessions,
            out,
            load_procedure(procedure),
            mode.value,
            val,
            epochs,
            imgsz,
            stride,
            weights=weights,
            progress=show,
            task=task.value,
            device=training_device(device),
            cell_epochs=cell_epochs,
            base_model=base_model,
            seed=seed,
            cell_images=None if cell_images is None else cell_images.value,
        )
    finally:
        bar.stop()
    for cell, info in manifest["cells"].items():
        metric = f"val top-1 {info['val_top1']:.3f}" if "val_top1" in info else f"val mAP50 {info['val_map50']:.3f}"
        typer.echo(f"  model {cell}: stages {info['stages']}, {metric}, {info['seconds_per_epoch']:.1f} s/epoch")
    typer.echo(f"wrote {out}")


@app.command("similarity")
def train_similarity(
    data: DataOpt,
    out: Annotated[Path, typer.Option(help="New folder for model.safetensors and model.json.")],
    config: OptionalConfigOpt = None,
    epochs: EpochsOpt = None,
    seed: SeedOpt = 0,
    device: DeviceOpt = None,
    init: Annotated[
        Path | None,
        typer.Option(
            help="Fine-tune: start from this trained model (its architecture and normalisation), e.g. an FPHA model on sessions:DIR.", show_default=False
        ),
    ] = None,
) -> None:
    """Train the Siamese Transformer on same/different-action pairs; 15% of the sequences (per action) validate and set the threshold.

    Data: fpha:DIR (FPHA's Hand_pose_annotation_v1), or sessions:DIR (analysed sessions; actions the simulator's truth marks as
    done with the wrong motion are their own class). Fine-tuning an FPHA model on session data: --init MODEL_DIR.
    The configuration is --config's (default: default), or with --init that model's.
    """
    from analysis.similarity.evaluation import train_and_save

    if out.exists() and any(out.iterdir()):
        raise AsmcheckError(out, "already exists and is not empty (nothing was overwritten)")
    motions = load_motions(data)
    start = None
    if init is not None:
        if config is not None:
            raise AsmcheckError(init, "--init takes the configuration of that model: leave out --config")
        from analysis.similarity.evaluation import with_epochs
        from analysis.similarity.model import load_model

        base = load_model(init)
        cfg = with_epochs(base.config, epochs)
        start = base.network.state_dict()
    else:
        cfg = similarity_config(config or SimilarityConfig.default, epochs)
    with progress_bar("train") as bar:
        task = bar.add_task("train similarity", total=cfg.epochs)
        result = train_and_save(
            motions,
            out,
            cfg,
            data,
            seed,
            training_device(device),
            init=start,
            init_source=None if init is None else str(init),
            progress=lambda e, n, h: bar.update(task, completed=e, description=f"val acc {h['val_accuracy']:.3f}"),
        )
    typer.echo(f"validation: accuracy {result.val['accuracy']:.3f}, ROC-AUC {result.val['auc']:.3f} at threshold {result.threshold:.3f}")
    typer.echo(f"trained in {result.seconds:.0f} s ({result.step_ms:.0f} ms per step of {cfg.batch} pairs); wrote {out}")
