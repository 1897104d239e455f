"""Opening a recording: the native viewer where there is a display, or the web viewer on loopback.

Serving uses the ``rerun`` binary shipped in the rerun-sdk wheel (``rerun_cli/rerun``), started
directly rather than through its Python wrapper, so that stopping it stops the server: the
wrapper would leave its native child running with the ports open. Both the gRPC data server and
the web viewer bind to ``127.0.0.1`` unless the caller asks for another address.
"""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO
from urllib.parse import quote

import rerun as rr

from recorder.errors import AsmcheckError, SessionError

logger = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"


def rrd_version(path: Path) -> str:
    """The Rerun version that wrote an ``.rrd`` (from its ``RRF2`` header), e.g. ``"0.41.0"``."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except FileNotFoundError:
        raise SessionError(path, "missing: run `asmcheck analyze` (or `asmcheck review --save`) first") from None
    if len(head) < 8 or head[:4] != b"RRF2":
        raise SessionError(path, "not a Rerun recording (.rrd)")
    return ".".join(str(b) for b in head[4:7])


def check_rrd(path: Path) -> str:
    """The recording's version, or a clear error where this rerun-sdk cannot read it."""
    version = rrd_version(path)
    ours = rr.__version__.split(".")[:2]
    if version.split(".")[:2] != ours:
        raise SessionError(
            path,
            f"written by Rerun {version}, this asmcheck uses rerun-sdk {rr.__version__}: "
            "write it again with `asmcheck review SESSION --save PATH` (or `asmcheck analyze --from review`)",
        )
    return version


def rerun_binary() -> Path:
    """The ``rerun`` executable inside the installed rerun-sdk."""
    import rerun_cli

    path = Path(rerun_cli.__file__).parent / "rerun"
    if not path.is_file():
        raise AsmcheckError(path, "missing: the rerun-sdk installation has no viewer binary")
    return path


def viewer_env() -> dict[str, str]:
    """Environment for the viewer binary: a private config folder in which Rerun's usage analytics are
    switched off (with its own ``rerun analytics disable``), so that it never tries the network."""
    config = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "asmcheck" / "rerun-config"
    env = {**os.environ, "XDG_CONFIG_HOME": str(config)}
    if not (config / "rerun" / "analytics.json").exists():
        config.mkdir(parents=True, exist_ok=True)
        subprocess.run([str(rerun_binary()), "analytics", "disable"], env=env, capture_output=True, timeout=60, check=True)
    return env


def has_display() -> bool:
    """Whether a native window can open (X11 or Wayland)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def open_native(path: Path) -> subprocess.Popen:
    """Open the recording in the native viewer (needs a display)."""
    check_rrd(path)
    if not has_display():
        raise AsmcheckError(path, "no display (DISPLAY / WAYLAND_DISPLAY unset): use --serve for the web viewer, or copy the file")
    return subprocess.Popen([str(rerun_binary()), str(path)], env=viewer_env())


def free_port(bind: str = LOOPBACK) -> int:
    """A TCP port that is free on ``bind`` now (binding is local: nothing is sent anywhere).

    Raises
    ------
    AsmcheckError
        Where ``bind`` is no address of this computer (or not an address at all).
    """
    try:
        with socket.socket() as s:
            s.bind((bind, 0))
            return int(s.getsockname()[1])
    except OSError as exc:
        raise AsmcheckError(None, f"--bind {bind}: cannot listen on that address ({exc.strerror or exc})") from None


def stop_process(process: subprocess.Popen) -> None:
    """Terminate a viewer process and wait for it (killed after 10 s)."""
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


@dataclass
class Server:
    """A running web-viewer server for one recording."""

    process: subprocess.Popen
    url: str
    grpc_port: int
    web_port: int
    log: IO[bytes]

    def stop(self) -> None:
        """Stop the server (and its ports)."""
        stop_process(self.process)
        self.log.close()


def wait_listening(host: str, port: int, process: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise AsmcheckError(None, f"the rerun server exited with code {process.returncode} before it listened on {host}:{port}")
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.2)
    raise AsmcheckError(None, f"the rerun server did not listen on {host}:{port} within {timeout_s:.0f} s")


def serve(path: Path, bind: str = LOOPBACK, grpc_port: int = 0, web_port: int = 0, timeout_s: float = 60.0) -> Server:
    """Serve a recording to the web viewer, both servers bound to ``bind`` (loopback by default).

    Ports 0 pick free ones. Returns once both listen; the URL opens the viewer on the recording.
    """
    check_rrd(path)
    free_port(bind)  # an address this computer does not have fails here, before any connection is tried
    grpc_port = grpc_port or free_port(bind)
    web_port = web_port or free_port(bind)
    cmd = [str(rerun_binary()), "--serve-web", str(path), "--bind", bind, "--port", str(grpc_port), "--web-viewer-port", str(web_port)]
    logger.info("serving %s: %s", path, " ".join(cmd))
    log = tempfile.TemporaryFile()  # noqa: SIM115 - lives as long as the server (closed by Server.stop); its messages explain a failed start
    process = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=viewer_env())
    host = LOOPBACK if bind in ("0.0.0.0", LOOPBACK) else bind
    try:
        wait_listening(host, grpc_port, process, timeout_s)
        wait_listening(host, web_port, process, timeout_s)
    except BaseException as exc:
        process.kill()
        process.wait()
        if not isinstance(exc, AsmcheckError):  # interrupted while starting
            log.close()
            raise
        log.seek(0)
        tail = log.read().decode(errors="replace").strip().splitlines()[-1:]
        log.close()
        raise AsmcheckError(path, f"{exc.problem}{': ' + tail[0] if tail else ''}") from None
    url = f"http://{host}:{web_port}/?url=" + quote(f"rerun+http://{host}:{grpc_port}/proxy", safe="")
    return Server(process, url, grpc_port, web_port, log)
