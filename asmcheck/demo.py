"""``asmcheck demo``: the whole product on the embedded default (the simulated station), end to end.

1. Simulate the sessions of :data:`PLAN` (in parallel processes): two correct sessions that train the
   stage models, a correct template session, and the test sessions: one correct and one per
   deviation, each by another operator.
2. Train the stage models (ultralytics, offline, from the packaged yaml) on the training sessions and
   the template session, and the similarity model on motions drawn from the simulator's motion
   model (``sim:N``, nothing rendered); both are kept in ``OUT/models`` and reused by a later run.
3. Analyse the template session and register it as the procedure's standard template.
4. Analyse every test session (``--jobs`` at a time) and compare each verdict with the simulator's
   truth (:func:`analysis.verdict.check_against_truth`).

Everything is resumable: sessions, models and analysis steps already in ``OUT`` are kept.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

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


PLAN: tuple[DemoSession, ...] = (
    DemoSession("train-1", "train", 201, 20),
    DemoSession("train-2", "train", 202, 21),
    DemoSession("template", "template", 200, 0),
    DemoSession("test-none", "test", 211, 1),
    DemoSession("test-skip-stage", "test", 212, 2, "skip-stage"),
    DemoSession("test-swap-order", "test", 213, 3, "swap-order"),
    DemoSession("test-rework", "test", 214, 4, "rework"),
    DemoSession("test-wrong-motion", "test", 215, 5, "wrong-motion"),
    DemoSession("test-incomplete", "test", 216, 6, "incomplete"),
)

#: rendering: half size, 10 frame sets per second (keeps the demo within minutes on 2 cores)
SCALE, FPS = 0.5, 10.0

#: MediaPipe thresholds for the simulator's rendered hand: lower presence and tracking confidence
#: keep the landmark model tracking it (hand fused in 80% of frame sets instead of 69%, README)
KEYPOINTS = (
    "settings.keypoints.detection_confidence=0.3",
    "settings.keypoints.presence_confidence=0.2",
    "settings.keypoints.tracking_confidence=0.2",
)


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo's training (the defaults fit the demo in minutes on 2 cores)."""

    stage_mode: str = "group"
    stage_epochs: int = 6
    stage_imgsz: int = 64
    stage_stride: int = 2
    similarity_sessions: int = 300
    similarity_epochs: int = 12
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
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_simulate, out / s.name, s) for s in todo]
        for fut in as_completed(futures):
            say(f"  simulated {fut.result()}")


def train_models(out: Path, config: DemoConfig, say: Callable[[str], None]) -> tuple[Path, Path]:
    """The stage models and the similarity model in ``out/models`` (trained unless already there)."""
    from recorder.config import load_procedure

    models = out / "models"
    models.mkdir(exist_ok=True)
    stages = models / "stages"
    if not (stages / "manifest.json").exists():
        from analysis.stage_models import train_stage_models

        sessions = [out / s.name for s in PLAN if s.role == "train"] + [out / s.name for s in PLAN if s.role == "template"]
        say(f"training the stage models ({config.stage_mode}, {config.stage_epochs} epochs, {config.stage_imgsz} px) on {len(sessions)} sessions ...")
        t0 = time.perf_counter()
        tmp = models / ".stages.incomplete"
        if tmp.exists():
            import shutil

            shutil.rmtree(tmp)
        train_stage_models(sessions, tmp, load_procedure(), config.stage_mode, 1, config.stage_epochs, config.stage_imgsz, config.stage_stride)
        tmp.rename(stages)
        say(f"  stage models trained in {time.perf_counter() - t0:.0f} s")
    else:
        say(f"stage models: {stages} (kept)")
    similarity = models / "similarity"
    if not (similarity / "model.json").exists():
        from analysis.motion_data import simulated_motions
        from analysis.similarity_eval import train_and_save, with_epochs
        from analysis.similarity_model import ModelConfig

        n = config.similarity_sessions
        say(f"training the similarity model on the actions of {n} simulated operators (motion model, nothing rendered) ...")
        t0 = time.perf_counter()
        tmp = models / ".similarity.incomplete"
        if tmp.exists():
            import shutil

            shutil.rmtree(tmp)
        result = train_and_save(simulated_motions(n), tmp, with_epochs(ModelConfig(), config.similarity_epochs), [f"sim:{n}"])
        tmp.rename(similarity)
        say(f"  similarity model trained in {time.perf_counter() - t0:.0f} s: validation accuracy {result.val['accuracy']:.3f} at {result.threshold:.3f}")
    else:
        say(f"similarity model: {similarity} (kept)")
    return stages, similarity


def demo_overrides(out: Path, stages: Path, similarity: Path) -> tuple[str, ...]:
    """The settings the demo analyses with: MediaPipe thresholds for renders, its models and templates, and the model's threshold."""
    threshold = json.loads((similarity / "model.json").read_text(encoding="utf-8"))["threshold"]
    return (
        *KEYPOINTS,
        f'settings.stages.models="{stages}"',
        f'settings.score.model="{similarity}"',
        f"settings.score.threshold={threshold:.6g}",
        f'templates.dir="{out / "templates"}"',
    )


def run_demo(out: Path, config: DemoConfig | None = None, say: Callable[[str], None] = logger.info, on_session: Callable | None = None) -> DemoResult:
    """Run the demo into ``out`` (see the module docstring).

    ``say`` receives one line per stage of the demo, ``on_session`` each test session's
    :class:`~analysis.batch.SessionResult` as it finishes.
    """
    from analysis.batch import analyze_sessions
    from analysis.templates import add_template, load_template
    from analysis.verdict import check_against_truth, read_report
    from recorder.config import load_procedure
    from recorder.sim.station import load_truth

    config = DemoConfig() if config is None else config
    start = time.perf_counter()
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    simulate_all(out, config.jobs, say)
    stages, similarity = train_models(out, config, say)
    overrides = demo_overrides(out, stages, similarity)
    steps = "review.build:ANALYZE_STEPS"
    template = out / next(s.name for s in PLAN if s.role == "template")
    procedure = load_procedure(None, overrides)
    if load_template(procedure) is None:
        say("analysing the template session ...")
        (res,) = analyze_sessions([template], jobs=1, steps=steps, overrides=overrides)
        if res.status == "error":
            raise AsmcheckError(template, f"analysis failed: {res.detail}")
        t = add_template(template, procedure)
        say(f"  registered {len(t.actions)} actions of {template.name} as the template in {t.folder}")
    else:
        say(f"template: {load_template(procedure).folder} (kept)")
    tests = [out / s.name for s in PLAN if s.role == "test"]
    say(f"analysing {len(tests)} test sessions ({config.jobs} at a time) ...")
    results = analyze_sessions(tests, jobs=config.jobs, steps=steps, overrides=overrides, on_result=on_session)
    demo = DemoResult(out)
    for r in results:
        truth = load_truth(r.session)
        if r.status in ("pass", "fail"):
            check = check_against_truth(read_report(r.session), truth["deviations"])
        else:
            check = {"expected": "fail" if truth["deviations"] else "pass", "verdict": r.status, "matches": False, "explained": [], "unexplained": []}
        deviation = truth["deviations"][0]["detail"] if truth["deviations"] else "none (a correct assembly)"
        demo.rows.append({"session": r.session.name, "truth": deviation, "result": r, "check": check, "rrd": r.session / "analysis" / "review.rrd"})
    demo.seconds = time.perf_counter() - start
    return demo
