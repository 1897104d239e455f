"""``asmcheck demo``: the whole job on simulated sessions, each verdict set against the simulator's truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def demo(
    out: Annotated[Path, typer.Option(help="Folder for the demo's sessions and templates (kept, and reused by a later run).")] = Path("out/demo"),
    jobs: Annotated[
        int, typer.Option("--jobs", "-j", min=1, help="Sessions simulated and analysed at once (one process each; more is faster with more cores).")
    ] = 2,
    stage_models: Annotated[
        Path | None,
        typer.Option(help="Stage models folder, e.g. from `asmcheck train stages` (default: the shipped asmcheck/models/stages).", show_default=False),
    ] = None,
    similarity_model: Annotated[
        Path | None,
        typer.Option(
            help="Similarity model folder, e.g. from `asmcheck train similarity` (default: the shipped asmcheck/models/similarity; its "
            "calibrated threshold is the floor of the template's thresholds).",
            show_default=False,
        ),
    ] = None,
) -> None:
    """The main job on the embedded default: simulate a station's sessions, register a template, analyse and judge every test
    session, and compare each verdict with the simulator's truth.

    Sessions: three correct ones become the template (its repetitions: the actions' threshold comes from how they score
    against each other), and six test sessions (one correct, one each with skip-stage, swap-order,
    rework, wrong-motion and incomplete) are analysed with `asmcheck analyze`'s steps. The models are the shipped ones
    (tools/make_demo_models.sh made them from other simulated sessions). Each test session's Rerun recording is
    `OUT/<session>/analysis/review.rrd` (`asmcheck review OUT/<session>`). Exit code 0 when it ran to the end.
    """
    from asmcheck.demo import SIMILARITY_MODEL, STAGE_MODELS, DemoConfig, run_demo

    config = DemoConfig(stage_models=stage_models or STAGE_MODELS, similarity_model=similarity_model or SIMILARITY_MODEL, jobs=jobs)
    result = run_demo(out, config, say=typer.echo, on_session=lambda r: typer.echo(f"  analysed {r.session.name}: {r.status}"))
    typer.echo("")
    typer.echo(f"{'session':<20} {'truth':<8} {'verdict':<10} {'matches':<8} reasons")
    for row in result.rows:
        c = row["check"]
        reasons = c["explained"] + [f"(not explained by the truth) {u}" for u in c["unexplained"]]
        detail = row["result"].detail if row["result"].status not in ("pass", "fail") else ""
        typer.echo(f"{row['session']:<20} {c['expected'].upper():<8} {c['verdict'].upper():<10} {'yes' if c['matches'] else 'NO':<8} {detail}")
        typer.echo(f"    truth: {row['truth']}")
        for r in reasons:
            typer.echo(f"    - {r}")
        typer.echo(f"    review: {row['rrd']}")
    typer.echo(f"verdicts matching the simulator's truth: {result.matching}/{len(result.rows)}; demo took {result.seconds / 60:.1f} min")
    typer.echo(f"open one in the viewer: asmcheck review {result.rows[0]['rrd'].parent.parent} (or --serve for the web viewer)")
