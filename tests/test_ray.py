"""``analyze DIR --executor ray``: sessions as Ray tasks on a real two-node cluster on 127.0.0.1.

The cluster (a head and a second node, 2 logical CPUs each, 80 MB object stores, no dashboard, token
authentication) is started once for the module with ``ray start`` and stopped by process id: its
processes are those whose command line holds the cluster's own temp folder, and their children, so no
other Ray on the computer is touched. Both nodes take 127.0.0.1 as their address, so every server
binds the loopback interface: ``ray start`` would replace 127.0.0.1 by the host's external address
(``services.resolve_ip_for_localhost``), which the start below leaves out.
"""

from __future__ import annotations

import importlib.util
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import psutil
import pytest
from conftest import REPO, needs_hand_model, write_session

from analysis.pipeline.batch_bench import batch_lines
from analysis.pipeline.ray_executor import ClusterError, RayOptions, check_capacity, is_loopback
from recorder.errors import AsmcheckError

# not imported here: the executor imports Ray itself, after choosing the loopback node address
pytestmark = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is not installed (pip install 'asmcheck[ray]')")


NODE_CPUS = 2
OBJECT_STORE = 80_000_000  # bytes; Ray's minimum is 75 MB


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Cluster:
    """A Ray cluster of this test module: its address, temp folder and the environment its nodes run in."""

    address: str
    temp_dir: Path
    env: dict[str, str]
    stopped: bool = field(default=False)

    def processes(self) -> list[psutil.Process]:
        """The cluster's processes: those whose command line names its temp folder, and all their children."""
        found: dict[int, psutil.Process] = {}
        for p in psutil.process_iter(["cmdline"]):
            if any(str(self.temp_dir) in arg for arg in p.info["cmdline"] or ()):
                found[p.pid] = p
                try:
                    found.update((c.pid, c) for c in p.children(recursive=True))
                except psutil.NoSuchProcess:
                    continue
        return [p for p in found.values() if _running(p)]

    def node_ids(self) -> set[str]:
        """The node id of each raylet (from its command line)."""
        ids = set()
        for p in self.processes():
            try:
                args = p.cmdline()
            except psutil.NoSuchProcess:
                continue
            if args and args[0].endswith("/raylet"):
                ids |= {a.removeprefix("--node_id=") for a in args if a.startswith("--node_id=")}
        return ids

    def stop(self) -> list[psutil.Process]:
        """SIGTERM every process of the cluster, SIGKILL what is left after 5 s; the processes still running then."""
        procs = self.processes()
        for p in procs:
            try:
                p.terminate()
            except psutil.NoSuchProcess:
                continue
        _, alive = psutil.wait_procs(procs, timeout=5)
        for p in alive:
            try:
                p.kill()
            except psutil.NoSuchProcess:
                continue
        psutil.wait_procs(alive, timeout=5)
        self.stopped = True
        return self.processes()


def _running(p: psutil.Process) -> bool:
    try:
        return p.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


RAY_START = """
import sys
import ray._private.services as services
services.resolve_ip_for_localhost = lambda host: host  # keep the node on 127.0.0.1
from ray.scripts.scripts import main
sys.argv = ["ray", "start", *sys.argv[1:]]
main()
"""


def _ray_start(env: dict[str, str], *args: str) -> None:
    common = ["--node-ip-address", "127.0.0.1", "--num-cpus", str(NODE_CPUS), "--object-store-memory", str(OBJECT_STORE), "--disable-usage-stats"]
    done = subprocess.run([sys.executable, "-c", RAY_START, *args, *common], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]


@pytest.fixture(scope="module")
def ray_cluster():
    """A head on 127.0.0.1 and a second node with its own resources (``second_node``), stopped at the end."""
    temp_dir = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))  # short: Ray's socket paths must fit 107 bytes
    auth = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    saved = {k: os.environ.get(k) for k in auth}
    os.environ.update(auth)  # the drivers of the tests, in this process and in the ones it starts
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    port = _free_port()
    cluster = Cluster(f"127.0.0.1:{port}", temp_dir, env)
    try:
        _ray_start(env, "--head", "--port", str(port), "--include-dashboard", "false", "--temp-dir", str(temp_dir), "--resources", '{"head_node": 1}')
        _ray_start(env, "--address", cluster.address, "--resources", '{"second_node": 1}')
        yield cluster
    finally:
        left = cluster.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        shutil.rmtree(temp_dir, ignore_errors=True)
        assert left == [], f"Ray processes left running: {left}"


@dataclass(frozen=True)
class Recordings:
    """Two small synthetic recordings (``s0`` of 6 frames, ``s1`` of 9) as written (``raw``) and analysed
    by ``asmcheck analyze FOLDER --jobs 1`` (``local``, the default steps), the reference of the Ray runs."""

    raw: Path
    local: Path
    exit_code: int  # of that analyze
    stdout: str


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory, cli) -> Recordings:
    root = tmp_path_factory.mktemp("recordings")
    for i, n in enumerate([6, 9]):
        write_session(root / "raw" / f"s{i}", n_frames=n)
    shutil.copytree(root / "raw", root / "local")
    result = cli("analyze", root / "local", "--jobs", "1")
    return Recordings(root / "raw", root / "local", result.exit_code, result.stdout)


def _output_hashes(session: Path) -> dict[str, dict[str, list]]:
    """Per step, the size and BLAKE2b hash of each output as its manifest records them (not the times). The
    review recording is left out (a Rerun recording carries its own id and times) but must be there."""
    assert (session / "analysis" / "review.rrd").is_file()
    out = {}
    for manifest in sorted((session / "analysis" / ".steps").glob("*.json")):
        if manifest.stem == "review":
            continue
        recorded = json.loads(manifest.read_text())["outputs"]
        out[manifest.stem] = {name: [entry[0], entry[2]] for name, entry in recorded.items()}
    return out


def test_batch_lines_give_rays_overhead_against_processes() -> None:
    rows = [{"executor": "--jobs 2", "seconds": 100.0, "per_hour": 144.0, "statuses": ["pass"] * 4}]
    rows.append({"executor": "--executor ray", "seconds": 104.0, "per_hour": 138.5, "statuses": ["pass", "pass", "fail", "error"]})
    result = {"sessions": 4, "minutes": 2.0, "cpus": 2, "jobs": 2, "rows": rows, "ray_start_stop_s": 9.5, "cpu_per_minute": {"sync": 1.0, "keypoints2d": 20.0}}
    lines = batch_lines(result)
    assert "138.5 sessions/h  (1 error, 1 fail, 2 pass)" in lines[2]
    assert "Ray's overhead: +4.0%, its start and stop included (an empty local Ray starts and stops in 9.5 s)" in lines[3]
    assert lines[4].endswith("21.0 s: sync 1.0 s, keypoints2d 20.0 s")


def test_loopback_addresses() -> None:
    assert all(is_loopback(a) for a in ("127.0.0.1:6379", "localhost:6379", "[::1]:6379", "127.0.0.2"))
    assert not any(is_loopback(a) for a in ("10.0.0.5:6379", "head.plant:6379", "[fd00::2]:6379"))


def test_capacity_check_names_the_largest_node() -> None:
    nodes = [{"Alive": True, "Resources": {"CPU": 2.0, "memory": 4e9}}, {"Alive": False, "Resources": {"CPU": 16.0}}]
    check_capacity(nodes, RayOptions(cpus_per_session=2, memory_per_session_gb=3))
    with pytest.raises(ClusterError, match="largest node of the cluster has 2 CPUs"):
        check_capacity(nodes, RayOptions(cpus_per_session=4))
    with pytest.raises(ClusterError, match=r"has 4\.0 GB"):
        check_capacity(nodes, RayOptions(memory_per_session_gb=8))


def test_ray_options_need_the_ray_executor_and_a_folder(cli, session_dir: Path) -> None:
    result = cli("analyze", session_dir.parent, "--address", "127.0.0.1:6379")
    assert isinstance(result.exception, AsmcheckError) and "--address applies to --executor ray" in str(result.exception)
    result = cli("analyze", session_dir, "--executor", "ray")
    assert "analyses a folder of sessions" in str(result.exception)
    result = cli("analyze", session_dir.parent, "--executor", "ray", "--jobs", "2")
    assert "--jobs applies to --executor processes" in str(result.exception)


def test_an_address_with_no_cluster_is_one_line(cli, session_dir: Path) -> None:
    result = cli("analyze", session_dir.parent, "--executor", "ray", "--address", f"127.0.0.1:{_free_port()}")
    assert isinstance(result.exception, ClusterError)
    assert str(result.exception).startswith("no Ray cluster at 127.0.0.1:") and "\n" not in str(result.exception)


@needs_hand_model
@pytest.mark.slow
def test_two_node_cluster_gives_the_outputs_of_one_process(ray_cluster: Cluster, recordings: Recordings, tmp_path: Path) -> None:
    """Six sessions (three copies each of two recordings) through ``--executor ray --address``: the outputs of
    ``--jobs 1`` on the two recordings, hash for hash, and each line names the node (of the two) that Ray chose."""
    local = recordings.local
    on_ray = tmp_path / "ray"
    for i in range(6):
        shutil.copytree(recordings.raw / f"s{i % 2}", on_ray / f"s{i}")
    assert recordings.exit_code == 0, recordings.stdout
    # a real process: a driver joins the cluster with the environment the cluster was started in (Ray reads its
    # authentication token once per process, and another test of this process may have imported Ray before)
    cmd = [sys.executable, "-m", "asmcheck", "analyze", str(on_ray), "--executor", "ray", "--address", ray_cluster.address]
    result = subprocess.run(cmd, env={**ray_cluster.env, "COLUMNS": "200"}, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, (result.stdout, result.stderr)
    assert f"on the Ray cluster at {ray_cluster.address}" in result.stdout
    nodes = ray_cluster.node_ids()
    assert len(nodes) == 2
    for i in range(6):
        line = next(ln for ln in result.stdout.splitlines() if ln.startswith(f"s{i}: "))
        node = line.split(" on node 127.0.0.1 ", 1)[1].split(")", 1)[0]
        assert any(n.startswith(node) for n in nodes), line
        assert _output_hashes(on_ray / f"s{i}") == _output_hashes(local / f"s{i % 2}"), f"s{i}"
    assert "6 sessions: 6 no verdict" in result.stdout


def _pool_owner(cluster: Cluster, timeout_s: float) -> psutil.Process:
    """The Ray worker whose keypoints step has started its spawned view processes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for p in cluster.processes():
            try:
                if "spawn_main" in " ".join(p.cmdline()) and p.parent() is not None and p.parent().name().startswith("ray::"):
                    return p.parent()
            except psutil.NoSuchProcess:
                continue
        time.sleep(0.05)
    raise AssertionError(f"no Ray worker ran keypoints2d within {timeout_s:.0f} s")


@needs_hand_model
@pytest.mark.slow
def test_a_worker_killed_in_keypoints2d_is_retried_and_resumes(ray_cluster: Cluster, recordings: Recordings, tmp_path: Path) -> None:
    """SIGKILL the Ray worker running a session's keypoints2d: Ray reruns the task, which skips the steps
    already done and ends with the outputs of a clean run (the recording ``s1`` analysed by ``--jobs 1``);
    the killed worker's view processes are gone."""
    clean = recordings.local / "s1"
    folder = tmp_path / "ray"
    shutil.copytree(recordings.raw / "s1", folder / "s")
    assert recordings.exit_code == 0 and "2 sessions: 2 no verdict" in recordings.stdout, recordings.stdout
    cmd = [sys.executable, "-m", "asmcheck", "analyze", str(folder), "--executor", "ray", "--address", ray_cluster.address, "--cpus-per-session", "2"]
    proc = subprocess.Popen(cmd, env={**ray_cluster.env, "COLUMNS": "200"}, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        worker = _pool_owner(ray_cluster, 120)
        views = worker.children(recursive=True)
        worker.send_signal(signal.SIGKILL)
        _, alive = psutil.wait_procs([worker, *views], timeout=5)
        assert alive == []
        out, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, (out, err)
    assert "s: no verdict" in out
    log = (folder / "s" / "analysis" / "analyze.log").read_text()  # the retry's log
    assert "sync: skipped (up to date)" in log and "keypoints2d: running (not run yet)" in log
    assert _output_hashes(folder / "s") == _output_hashes(clean)
    assert not list((folder / "s" / "analysis").rglob("*.incomplete")) and not list((folder / "s" / "analysis").rglob("*.tmp"))
