"""Bad input through the real command line: one table of faults that each end in exit code 2 and one
line on stderr naming the file (no traceback, no existing file changed), and a table of faults that are
tolerated (a damaged segment is read past and reported, an unreadable step manifest reruns its step).

The faults run through the console script's entry point (``asmcheck.cli.main``) in the test process, one
after another, with its stdout, stderr, log lines and exit code captured (``conftest.run_main``); each works
on its own copy of a five-frame synthetic session (or a copy of a shipped model folder). The tolerated
faults run through the same entry point, one command each.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, assert_one_line_error, damage_segment, run_main, write_session
from motion_fakes import motion, write_fpha

pytestmark = pytest.mark.slow

SHIPPED = REPO / "asmcheck" / "models"
NOT_UTF8 = b'{"schema_version": 1, "name": "\xff\xfe"}'


@dataclass(frozen=True)
class Fault:
    """One bad input: ``make(folder)`` prepares it in an empty folder and returns the command line and
    the file the one error line must name; ``problem`` is a further needle of that line (``None``: a
    usage error of the command line parser, checked for exit code 2 and no traceback only)."""

    make: Callable[[Path], tuple[list[str | Path], Path | None]]
    problem: str | None


def folder_hash(folder: Path) -> dict[str, str]:
    """BLAKE2b of every file under ``folder``, by relative path."""
    return {str(p.relative_to(folder)): hashlib.blake2b(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


# --- builders of bad input ----------------------------------------------------------------------

TEMPLATE_SESSION: dict[str, Path] = {}  # one written session, copied by every fault that needs one


def session(folder: Path) -> Path:
    """A copy of a complete 5-frame synthetic session at ``folder/s``."""
    return Path(shutil.copytree(TEMPLATE_SESSION["s"], folder / "s"))


def write(path: Path, content: bytes | str | None) -> Path:
    """Replace a file by ``content`` (``None``: a folder of that name instead)."""
    if path.is_dir():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)
    if content is None:
        path.mkdir()
    elif isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


def half(path: Path) -> bytes:
    """The first half of a file's bytes (a truncated file)."""
    data = path.read_bytes()
    return data[: len(data) // 2]


def session_file(name: str, content: Callable[[Path], bytes | str | None], *command: str) -> Callable[[Path], tuple[list, Path]]:
    """A session whose file ``name`` is replaced by ``content(original path)``, given to ``command``."""

    def make(folder: Path) -> tuple[list, Path]:
        s = session(folder)
        path = s / name
        write(path, content(path))
        return [*command, s], path

    return make


def rig_file(content: bytes | str | None) -> Callable[[Path], tuple[list, Path]]:
    def make(folder: Path) -> tuple[list, Path]:
        path = write(folder / "rig.json", content)
        return ["info", "--rig", path], path

    return make


def procedure_file(content: Callable[[str], bytes | str | None]) -> Callable[[Path], tuple[list, Path]]:
    """``info --procedure FILE`` with FILE made from the default procedure's text."""

    def make(folder: Path) -> tuple[list, Path]:
        path = write(folder / "procedure.toml", content((REPO / "recorder" / "default_procedure.toml").read_text()))
        return ["info", "--procedure", path], path

    return make


def stage_models(edit: Callable[[Path], Path]) -> Callable[[Path], tuple[list, Path]]:
    """``eval stages`` on a copy of the shipped stage models, changed by ``edit`` (returns the file to blame)."""

    def make(folder: Path) -> tuple[list, Path]:
        models = Path(shutil.copytree(SHIPPED / "stages", folder / "stages"))
        return ["eval", "stages", "--models", models, "--sessions", folder / "never-read"], edit(models)

    return make


def edit_manifest(change: Callable[[dict], None]) -> Callable[[Path], Path]:
    def edit(models: Path) -> Path:
        path = models / "manifest.json"
        manifest = json.loads(path.read_text())
        change(manifest)
        path.write_text(json.dumps(manifest))
        return path

    return edit


class Payload:
    """Pickles as a call that writes a marker file: unpickling it runs code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"import pathlib; pathlib.Path({str(self.marker)!r}).write_text('ran')",))


def pickle_payload(path: Path) -> Path:
    import torch

    torch.save({"model": Payload(path.parent / "marker")}, path)
    return path


def similarity_model(edit: Callable[[Path], Path]) -> Callable[[Path], tuple[list, Path]]:
    """``eval similarity`` on a copy of the shipped similarity model, changed by ``edit``, over a few synthetic FPHA motions."""

    def make(folder: Path) -> tuple[list, Path]:
        model = Path(shutil.copytree(SHIPPED / "similarity", folder / "similarity"))
        rng = np.random.default_rng(0)
        write_fpha(folder / "fpha", [motion(k % 2, 20, rng, subject="Subject_1") for k in range(4)])
        return ["eval", "similarity", "--model", model, "--data", f"fpha:{folder / 'fpha'}"], edit(model)

    return make


def analyze_with_stage_models(edit: Callable[[Path], Path]) -> Callable[[Path], tuple[list, Path]]:
    def make(folder: Path) -> tuple[list, Path]:
        models = Path(shutil.copytree(SHIPPED / "stages", folder / "stages"))
        return ["analyze", "--set", f"settings.stages.models='{models}'", session(folder)], edit(models)

    return make


def replace(name: str, content: bytes | str | None) -> Callable[[Path], Path]:
    return lambda folder: write(folder / name, content)


def analysed_output(name: str, content: bytes | str, *command: str) -> Callable[[Path], tuple[list, Path]]:
    """A session whose ``analysis/<name>`` holds ``content``, given to ``command`` (SESSION last but for options after it)."""

    def make(folder: Path) -> tuple[list, Path]:
        s = session(folder)
        (s / "analysis").mkdir()
        path = Path(os.path.normpath(write(s / "analysis" / name, content)))
        return [{"SESSION": s, "OUT": folder / "out"}.get(c, c) for c in command], path

    return make


TS = "streams/left.ts.csv"

FAULTS: dict[str, Fault] = {
    # session.json
    "session-json-not-utf8": Fault(session_file("session.json", lambda p: NOT_UTF8, "info"), "not UTF-8 text"),
    "session-json-list": Fault(session_file("session.json", lambda p: "[1, 2]", "info"), "expected a JSON object, got a list"),
    "session-json-empty": Fault(session_file("session.json", lambda p: "", "info"), "empty"),
    "session-json-truncated": Fault(session_file("session.json", half, "analyze"), "not valid JSON"),
    "session-json-folder": Fault(session_file("session.json", lambda p: None, "info"), "a folder, expected a file"),
    "session-json-missing": Fault(lambda f: (["info", (s := session(f))], (s / "session.json").unlink() or s / "session.json"), "missing"),
    # the session's calibration.json (read by the first step that needs the rig)
    "session-rig-not-utf8": Fault(analysed_output("../calibration.json", NOT_UTF8, "review", "--save", "OUT", "SESSION"), "not UTF-8 text"),
    "session-rig-list": Fault(analysed_output("../calibration.json", "[]", "review", "--save", "OUT", "SESSION"), "expected a JSON object, got a list"),
    # a rig file given with --rig
    "rig-not-utf8": Fault(rig_file(NOT_UTF8), "not UTF-8 text"),
    "rig-list": Fault(rig_file("[]"), "expected a JSON object, got a list"),
    "rig-empty": Fault(rig_file(""), "empty"),
    "rig-truncated": Fault(rig_file((REPO / "calib_data" / "default_rig.json").read_text()[:200]), "not valid JSON"),
    "rig-folder": Fault(rig_file(None), "a folder, expected a file"),
    "rig-missing": Fault(lambda f: (["info", "--rig", f / "none.json"], f / "none.json"), "not found"),
    # procedure files
    "procedure-not-utf8": Fault(procedure_file(lambda text: text.encode() + b"\n# \xff\n"), "not UTF-8 text"),
    "procedure-truncated": Fault(procedure_file(lambda text: text[: len(text) // 3] + "\n[[stages"), "not valid TOML"),
    "procedure-folder": Fault(procedure_file(lambda text: None), "a folder, expected a file"),
    "procedure-missing": Fault(lambda f: (["info", "--procedure", f / "none.toml"], f / "none.toml"), "not found"),
    "procedure-unknown-key": Fault(procedure_file(lambda text: text.replace("depth_weight = 0.2", "depth_wieght = 0.2")), "unknown key"),
    "procedure-wrong-type": Fault(procedure_file(lambda text: text.replace("depth_weight = 0.2", 'depth_weight = "heavy"')), "depth_weight"),
    "session-procedure-not-utf8": Fault(session_file("procedure.toml", lambda p: p.read_bytes() + b"\n# \xff\n", "analyze"), "not UTF-8 text"),
    "session-procedure-garbage": Fault(session_file("procedure.toml", lambda p: "stages = [", "analyze"), "not valid TOML"),
    # timestamp tables
    "ts-not-utf8": Fault(session_file(TS, lambda p: p.read_bytes().replace(b"\n1,", b"\n\xff,", 1), "info"), "not UTF-8 text"),
    "ts-no-header": Fault(session_file(TS, lambda p: "1,2,3\n", "info"), "not a timestamp table"),
    "ts-empty": Fault(session_file(TS, lambda p: "", "info"), "not a timestamp table"),
    "ts-folder": Fault(session_file(TS, lambda p: None, "info"), "a folder, expected a file"),
    "ts-missing": Fault(lambda f: (["info", (s := session(f))], (s / TS).unlink() or s / TS), "timestamp file missing"),
    # stage model folders
    "stages-missing-key": Fault(stage_models(edit_manifest(lambda m: m.pop("task"))), "task: Field required"),
    "stages-dotdot": Fault(stage_models(edit_manifest(lambda m: m["cells"]["0"].update(file="../../etc/passwd"))), "leaves the model folder"),
    "stages-manifest-not-utf8": Fault(stage_models(replace("manifest.json", NOT_UTF8)), "not UTF-8 text"),
    "stages-manifest-list": Fault(stage_models(replace("manifest.json", "[]")), "expected a JSON object, got a list"),
    "stages-pickle-payload": Fault(stage_models(lambda m: pickle_payload(m / "model_0.pt")), "holds Python objects beyond tensors"),
    "stages-weights-missing": Fault(stage_models(lambda m: (m / "model_0.pt").unlink() or m / "model_0.pt"), "missing"),
    "stages-a-file": Fault(stage_models(lambda m: write(m, "a file")), "not a folder"),
    "stages-via-set": Fault(analyze_with_stage_models(replace("manifest.json", NOT_UTF8)), "not UTF-8 text"),
    # similarity model folders
    "similarity-json-not-utf8": Fault(similarity_model(replace("model.json", NOT_UTF8)), "not UTF-8 text"),
    "similarity-json-list": Fault(similarity_model(replace("model.json", "[]")), "expected a JSON object, got a list"),
    "similarity-truncated-weights": Fault(similarity_model(lambda m: write(m / "model.safetensors", half(m / "model.safetensors"))), "not a safetensors file"),
    "similarity-pickle-payload": Fault(similarity_model(lambda m: pickle_payload(m / "model.safetensors")), "not a safetensors file"),
    # settings on the command line
    "set-unknown-key": Fault(lambda f: (["info", "--set", "settings.smoothing.windw=3"], None), "unknown key 'settings.smoothing.windw'"),
    "set-wrong-type": Fault(lambda f: (["info", "--set", "settings.smoothing.window='wide'"], None), "settings.smoothing.window"),
    "set-bad-syntax": Fault(lambda f: (["info", "--set", "settings.smoothing.window"], None), "--set 'settings.smoothing.window': expected KEY=VALUE"),
    # usage errors of the parser
    "usage-bad-choice": Fault(lambda f: (["eval", "similarity", "--protocol", "c"], None), None),
    "usage-jobs-zero": Fault(lambda f: (["analyze", "--jobs", "0", f], None), None),
    "usage-no-session": Fault(lambda f: (["analyze"], None), None),
    "usage-unknown-command": Fault(lambda f: (["analyse-all"], None), None),
    # commands on missing or unready input
    "analyze-missing-session": Fault(lambda f: (["analyze", f / "nowhere"], f / "nowhere"), "session folder not found"),
    "analyze-a-file": Fault(lambda f: (["analyze", write(f / "file", "x")], f / "file"), "not a folder"),
    "review-missing-session": Fault(lambda f: (["review", "--save", f / "x.rrd", f / "nowhere"], f / "nowhere"), "session folder not found"),
    "import-missing-video": Fault(
        lambda f: (["import", f / "new", "--video", f / "none.mp4", "--calibration", REPO / "calib_data" / "default_rig.json"], f / "none.mp4"), None
    ),
    "calibrate-empty-folder": Fault(lambda f: (["calibrate", "run", (f / "boards").mkdir() or f / "boards", "--out", f / "rig.json"], f / "boards"), None),
    "template-add-unanalysed": Fault(lambda f: (["template", "add", "--templates", f / "t", s := session(f)], s / "analysis" / "actions.json"), "missing"),
    "export-unanalysed": Fault(lambda f: (["export", s := session(f), "--csv", f / "o.csv"], s / "analysis" / "keypoints3d.parquet"), "missing"),
    # damaged step outputs read by a later command
    "export-garbage-keypoints": Fault(analysed_output("keypoints3d.parquet", b"PAR1 not parquet", "export", "SESSION", "--csv", "OUT"), "not a Parquet table"),
    "template-actions-not-utf8": Fault(analysed_output("actions.json", NOT_UTF8, "template", "add", "SESSION"), "not UTF-8 text"),
    "template-actions-list": Fault(analysed_output("actions.json", "[]", "template", "add", "SESSION"), "expected a JSON object, got a list"),
}


@dataclass(frozen=True)
class Ran:
    """A fault's command, the file to blame, its result, and the input folder's files before and after."""

    args: list
    blamed: Path | None
    returncode: int
    stdout: str
    stderr: str
    before: dict[str, str]
    after: dict[str, str]


@pytest.fixture(scope="module")
def ran(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Ran]:
    """Every fault of ``FAULTS`` prepared and run in this process, one after another."""
    root = tmp_path_factory.mktemp("faults")
    TEMPLATE_SESSION["s"] = write_session(root / "template", n_frames=5)
    prepared = {}
    for name, fault in FAULTS.items():
        folder = root / name
        folder.mkdir()
        args, blamed = fault.make(folder)
        prepared[name] = (folder, args, blamed, folder_hash(folder))

    def run(name: str) -> Ran:
        folder, args, blamed, before = prepared[name]
        result = run_main(*args)
        return Ran(args, blamed, result.returncode, result.stdout, result.stderr, before, {k: v for k, v in folder_hash(folder).items() if k in before})

    return {name: run(name) for name in prepared}


@pytest.mark.parametrize("name", list(FAULTS))
def test_a_fault_is_one_line_naming_the_file(ran: dict[str, Ran], name: str) -> None:
    r = ran[name]
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == 2, (r.args, r.stdout, r.stderr)
    assert r.after == r.before, "an existing file changed"
    if FAULTS[name].problem is None and r.blamed is None:  # a usage error: typer's own text
        return
    needles = [n for n in (None if r.blamed is None else str(r.blamed), FAULTS[name].problem) if n is not None]
    assert_one_line_error(_Result(r.returncode, r.stderr), *needles)


def test_the_fault_table_is_large() -> None:
    assert len(FAULTS) >= 40


@dataclass(frozen=True)
class _Result:
    returncode: int
    stderr: str


# --- tolerated faults ---------------------------------------------------------------------------


@pytest.mark.parametrize("manifest", [NOT_UTF8, b"[1, 2]", b"", b'{"step": "sync", "vers'], ids=["not-utf8", "list", "empty", "truncated"])
def test_an_unreadable_step_manifest_reruns_its_step(tmp_path: Path, manifest: bytes, caplog: pytest.LogCaptureFixture) -> None:
    from analysis.pipeline.runner import STEPS, run_pipeline

    s = write_session(tmp_path / "s", n_frames=5)
    (first,) = run_pipeline(s, steps=STEPS[:1])
    assert first.status == "ran"
    path = write(s / "analysis" / ".steps" / "sync.json", manifest)
    with caplog.at_level(logging.WARNING, logger="analysis.pipeline.runner"):
        (again,) = run_pipeline(s, steps=STEPS[:1])
    assert (again.status, again.reason) == ("ran", "manifest unreadable")
    (warning,) = [r.getMessage() for r in caplog.records]
    assert warning.startswith(f"{path}: ") and warning.endswith("; the step reruns")
    assert json.loads(path.read_text())["step"] == "sync"  # written anew
    (third,) = run_pipeline(s, steps=STEPS[:1])
    assert third.reason == "up to date"


# depth is decoded only where the point cloud uses it (frame sets 0 and 30): its damaged segment is the one holding frame 30
@pytest.mark.parametrize(("stream", "how", "segment"), [("left", "random", 1), ("kinect_depth", "random", 2)])
def test_a_damaged_segment_is_tolerated_and_reported(tmp_path: Path, stream: str, how: str, segment: int) -> None:
    s = write_session(tmp_path / "s", n_frames=40)
    path = damage_segment(s, stream, how, segment)
    before = folder_hash(s)
    result = run_main("review", s, "--save", tmp_path / "out.rrd")
    assert result.returncode in (0, 1) and "Traceback" not in result.stderr, result.stderr
    assert f"{path}: damaged segment" in result.stdout
    assert folder_hash(s) == before


def test_a_torn_events_log_line_is_left_out(tmp_path: Path) -> None:
    s = write_session(tmp_path / "s", n_frames=5)
    with (s / "events.jsonl").open("ab") as fh:
        fh.write(b'{"kind": "\xff"}\n')
    result = run_main("info", s)
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr


def test_an_output_edited_in_place_reruns_its_step_and_dependants(tmp_path: Path) -> None:
    from analysis.pipeline.runner import Step, run_pipeline

    def writer(name: str, source: str | None) -> Step:
        def run(ctx) -> list[str]:
            text = "first" if source is None else (ctx.analysis_dir / source).read_text()
            ctx.output(name).write_text(text.upper())
            return []

        return Step(name.split(".")[0], "test step", (name,), lambda s: [] if source is None else [s.analysis_dir / source], lambda p: {}, run)

    steps = (writer("a.txt", None), writer("b.txt", "a.txt"), writer("c.txt", "b.txt"))
    s = write_session(tmp_path / "s", n_frames=5)
    assert [o.status for o in run_pipeline(s, steps=steps)] == ["ran"] * 3
    assert [o.reason for o in run_pipeline(s, steps=steps)] == ["up to date"] * 3
    out = s / "analysis" / "a.txt"
    st = out.stat()
    out.write_text("FIRsT")  # same size
    os.utime(out, ns=(st.st_atime_ns, st.st_mtime_ns))  # same time
    assert [(o.status, o.reason) for o in run_pipeline(s, steps=steps)] == [("ran", "outputs changed"), ("ran", "inputs changed"), ("ran", "inputs changed")]
    assert out.read_text() == "FIRST"
