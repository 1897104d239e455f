"""``asmcheck demo``: the whole product on the embedded default (the simulated station), end to end.

1. Simulate the sessions of :data:`PLAN` (in parallel processes): three correct template sessions
   (the template's repetitions) and the test sessions, one correct and one per deviation, each by an
   operator and on a station (seed) that no model has seen.
2. Take the models shipped in ``asmcheck/models/`` (``tools/make_demo_models.sh`` made them, from
   simulated sessions: training them takes longer than the demo may, and stage models trained on
   the two or three sessions the demo could afford generalise poorly): a single YOLO stage
   classifier, and the Siamese similarity model (pretrained on the simulator's motion model,
   fine-tuned on 30 analysed sessions) with its calibrated threshold (the floor of every threshold).
3. Analyse the template sessions and register them as the procedure's standard template; the
   threshold from the three repetitions scored against each other
   (:mod:`analysis.verdict.thresholds`) is stored with the template, printed and judged with, as
   the product does where no threshold is set.
4. Analyse every test session (``--jobs`` at a time) and compare each verdict with the simulator's
   truth (:func:`analysis.verdict.verdict.check_against_truth`).

Everything is resumable: sessions, templates and analysis steps already in ``OUT`` are kept.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import as_completed
from dataclasses import dataclass, field
from pathlib import Path

from analysis.pipeline.workers import worker_pool
from recorder.errors import AsmcheckError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoSession:
    """One simulated session of the demo."""

    name: str
    role: str  # "train" | "template" | "test"
    seed: int
    operator: int
    deviation: str = "none"


#: seeds and operators of the demo: none of them was used to make the shipped models
#: (seeds 40-51, 100-103, 120-129, 140-145; operators 0-11); the template's three repetitions first
PLAN: tuple[DemoSession, ...] = (
    DemoSession("template", "template", 200, 30),
    DemoSession("template-2", "template", 201, 37),
    DemoSession("template-3", "template", 202, 38),
    DemoSession("test-none", "test", 211, 31),
    DemoSession("test-skip-stage", "test", 212, 32, "skip-stage"),
    DemoSession("test-swap-order", "test", 213, 33, "swap-order"),
    DemoSession("test-rework", "test", 214, 34, "rework"),
    DemoSession("test-wrong-motion", "test", 215, 35, "wrong-motion"),
    DemoSession("test-incomplete", "test", 216, 36, "incomplete"),
)

#: the shipped models: the stage classifier, and the similarity model with its calibrated threshold (``calibration.json``)
STAGE_MODELS = Path(__file__).resolve().parent / "models" / "stages"
SIMILARITY_MODEL = Path(__file__).resolve().parent / "models" / "similarity"

#: rendering: half size, 10 frame sets per second (keeps the demo within minutes on 2 cores)
SCALE, FPS = 0.5, 10.0

#: MediaPipe thresholds for the simulator's rendered hand: lower presence and tracking confidence
#: keep the landmark model tracking it (the hand is fused in more frame sets; docs/simulator.md)
KEYPOINTS = (
    "settings.keypoints.detection_confidence=0.3",
    "settings.keypoints.presence_confidence=0.2",
    "settings.keypoints.tracking_confidence=0.2",
)


@dataclass(frozen=True)
class DemoConfig:
    """The demo's models and parallelism."""

    stage_models: Path = STAGE_MODELS
    similarity_model: Path = SIMILARITY_MODEL
    jobs: int = 2


@dataclass
class DemoResult:
    """The demo's outcome per test session, and the time it took."""

    out: Path
    rows: list[dict] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def matching(self) -> int:
        return sum(r["check"]["matches"] for r in self.rows)


def _simulate(path: Path, s: DemoSession) -> str:
    from recorder.sim.station import SimOptions, simulate_session

    simulate_session(path, SimOptions(seed=s.seed, scale=SCALE, operator=s.operator, deviation=s.deviation, fps=FPS))
    return s.name


def _have_session(path: Path) -> bool:
    from recorder.session import open_session

    if not (path / "session.json").exists():
        return False
    try:
        return open_session(path).complete
    except AsmcheckError:
        return False


def simulate_all(out: Path, jobs: int, say: Callable[[str], None]) -> None:
    """Simulate every session of the plan that ``out`` does not hold yet (a broken one is redone)."""
    import shutil

    todo = [s for s in PLAN if not _have_session(out / s.name)]
    if not todo:
        say(f"sessions: all {len(PLAN)} already simulated")
        return
    for s in todo:
        if (out / s.name).exists():
            logger.warning("%s: incomplete, simulated again", out / s.name)
            shutil.rmtree(out / s.name)
    say(f"simulating {len(todo)} sessions ({jobs} at a time) ...")
    with worker_pool(jobs) as pool:
        futures = [pool.submit(_simulate, out / s.name, s) for s in todo]
        for fut in as_completed(futures):
            say(f"  simulated {fut.result()}")


def check_models(config: DemoConfig, say: Callable[[str], None]) -> tuple[Path, Path]:
    """The stage models and the similarity model the demo uses (an error names a missing one)."""
    if not (config.stage_models / "manifest.json").is_file():
        raise AsmcheckError(config.stage_models, "no stage models here (manifest.json); train them with `asmcheck train stages`")
    if not (config.similarity_model / "model.json").is_file():
        raise AsmcheckError(config.similarity_model, "no similarity model here (model.json); train one with `asmcheck train similarity`")
    say(f"stage models: {config.stage_models}")
    say(f"similarity model: {config.similarity_model} (calibrated threshold {model_threshold(config.similarity_model):g}, the floor)")
    return config.stage_models, config.similarity_model


def model_threshold(similarity: Path) -> float:
    """The similarity model's calibrated threshold (:func:`analysis.similarity.model.calibrated_threshold`): the floor of every threshold."""
    from analysis.similarity.model import calibrated_threshold

    return calibrated_threshold(similarity)[0]


def demo_overrides(out: Path, stages: Path, similarity: Path) -> tuple[str, ...]:
    """The settings the demo analyses with: MediaPipe thresholds for renders, its models and templates."""
    return (
        *KEYPOINTS,
        f'settings.stages.models="{stages}"',
        f'settings.score.model="{similarity}"',
        f'templates.dir="{out / "templates"}"',
    )


def run_demo(out: Path, config: DemoConfig | None = None, say: Callable[[str], None] = logger.info, on_session: Callable | None = None) -> DemoResult:
    """Run the demo into ``out`` (see the module docstring).

    ``say`` receives one line per stage of the demo, ``on_session`` each test session's
    :class:`~analysis.pipeline.batch.SessionResult` as it finishes.
    """
    from analysis.pipeline.batch import analyze_sessions
    from analysis.verdict.score import store_template_thresholds
    from analysis.verdict.templates import add_template, load_template
    from analysis.verdict.verdict import check_against_truth, read_report
    from recorder.config import load_procedure
    from recorder.sim.truth import truth_deviations

    config = DemoConfig() if config is None else config
    start = time.perf_counter()
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    simulate_all(out, config.jobs, say)
    stages, similarity = check_models(config, say)
    overrides = demo_overrides(out, stages, similarity)
    steps = "review.build:ANALYZE_STEPS"
    templates = [out / s.name for s in PLAN if s.role == "template"]
    procedure = load_procedure(None, overrides)
    if load_template(procedure) is None:
        say(f"analysing the {len(templates)} template sessions ({config.jobs} at a time) ...")
        for res in analyze_sessions(templates, jobs=config.jobs, steps=steps, overrides=overrides):
            if res.status == "error":
                raise AsmcheckError(res.session, f"analysis failed: {res.detail}")
        t = store_template_thresholds(add_template(templates, procedure), procedure)
        say(f"  registered {len(t.actions)} actions of {', '.join(p.name for p in templates)} as the template in {t.folder}")
        ths = ", ".join(f"action {a} {v['threshold']:.3g} ({v['source']})" for a, v in t.thresholds["actions"].items())
        say(f"  thresholds from the {len(templates)} repetitions: {ths}")
    else:
        say(f"template: {load_template(procedure).folder} (kept)")
    tests = [out / s.name for s in PLAN if s.role == "test"]
    say(f"analysing {len(tests)} test sessions ({config.jobs} at a time) ...")
    results = analyze_sessions(tests, jobs=config.jobs, steps=steps, overrides=overrides, on_result=on_session)
    demo = DemoResult(out)
    for r in results:
        deviations = truth_deviations(r.session)
        # no verdict or an error: nothing to compare, so it never matches
        report = read_report(r.session) if r.status in ("pass", "fail") else {"verdict": r.status, "failures": []}
        check = check_against_truth(report, deviations)
        deviation = deviations[0]["detail"] if deviations else "none (a correct assembly)"
        demo.rows.append({"session": r.session.name, "truth": deviation, "result": r, "check": check, "rrd": r.session / "analysis" / "review.rrd"})
    demo.seconds = time.perf_counter() - start
    return demo
