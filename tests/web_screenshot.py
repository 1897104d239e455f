"""Test helper: screenshot a web page in headless Chromium over the DevTools protocol (for the Rerun web viewer).

    python tests/web_screenshot.py URL OUT.png [--wait-s 150] [--settle-s 20] [--size 1600x1000]

Chromium (Debian's ``chromium``) runs with SwiftShader for WebGL, bound to 127.0.0.1 for its
debugging port, with a throw-away profile. The page is loaded, then the script waits until the
page has a ``<canvas>`` and no loading text, lets it settle, and saves ``Page.captureScreenshot``
(Playwright's screenshot can hang on the viewer's fonts; the protocol call does not).
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def find_chromium() -> str | None:
    """The Chromium executable, or None."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class _Cdp:
    def __init__(self, ws_url: str) -> None:
        import websocket

        self.ws = websocket.create_connection(ws_url, timeout=60, suppress_origin=True)
        self.next_id = 0

    def call(self, method: str, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})


def click(cdp: _Cdp, x: float, y: float, hold_s: float = 0.2) -> None:
    """A left click at page pixel ``(x, y)``, the button held ``hold_s`` (a viewer drawing few frames a
    second, e.g. on a software rasteriser, has to see it down)."""
    cdp.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y)
    time.sleep(0.2)
    cdp.call("Input.dispatchMouseEvent", type="mousePressed", x=x, y=y, button="left", buttons=1, clickCount=1)
    time.sleep(hold_s)
    cdp.call("Input.dispatchMouseEvent", type="mouseReleased", x=x, y=y, button="left", buttons=0, clickCount=1)
    time.sleep(0.2)


READY_JS = """(() => {
  const c = document.querySelector('canvas');
  const text = document.body ? document.body.innerText : '';
  return !!c && c.width > 100 && !/loading/i.test(text);
})()"""


def _png(cdp: _Cdp) -> bytes:
    return base64.b64decode(cdp.call("Page.captureScreenshot", format="png")["data"])


def _settled_png(cdp: _Cdp, settle_s: float, settled: Callable[[bytes], bool] | None) -> bytes:
    """The page as a PNG ``settle_s`` from now or, with ``settled``, the first of the shots taken every
    2 s before then that ``settled`` accepts (given the PNG's bytes)."""
    deadline = time.monotonic() + settle_s
    while settled is not None and time.monotonic() < deadline:
        png = _png(cdp)
        if settled(png):
            return png
        time.sleep(min(2.0, max(0.0, deadline - time.monotonic())))
    time.sleep(max(0.0, deadline - time.monotonic()))
    return _png(cdp)


def screenshot(
    url: str,
    out: Path,
    wait_s: float = 150.0,
    settle_s: float = 20.0,
    size: tuple[int, int] = (1600, 1000),
    on_ready: Callable[[_Cdp], None] | None = None,
    settled: Callable[[bytes], bool] | None = None,
) -> dict:
    """Load ``url``, wait for the viewer, save a PNG; returns timings. ``on_ready`` gets the DevTools
    connection once the page is ready, before it settles (e.g. to click in the viewer, :func:`click`).
    The PNG is taken ``settle_s`` after that or, with ``settled``, as soon as ``settled`` accepts one
    (:func:`_settled_png`)."""
    chromium = find_chromium()
    if chromium is None:
        raise RuntimeError("no chromium found (Debian: apt-get install chromium)")
    port = _free_port()
    # the profile is thrown away; a renderer still closing may leave a file behind in it
    with tempfile.TemporaryDirectory(prefix="asmcheck-chromium-", ignore_cleanup_errors=True) as profile:
        cmd = [
            chromium, "--headless=new", "--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--ignore-gpu-blocklist",
            f"--remote-debugging-port={port}", "--remote-debugging-address=127.0.0.1", f"--user-data-dir={profile}",
            f"--window-size={size[0]},{size[1]}", "--no-first-run", "--disable-background-networking", "about:blank",
        ]  # fmt: skip
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        t0 = time.monotonic()
        try:
            pages = None
            while time.monotonic() - t0 < 60:
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                        pages = [p for p in json.load(r) if p.get("type") == "page"]
                    if pages:
                        break
                except OSError:
                    time.sleep(0.5)
            if not pages:
                raise RuntimeError("chromium did not open its debugging port")
            cdp = _Cdp(pages[0]["webSocketDebuggerUrl"])
            cdp.call("Page.enable")
            cdp.call("Emulation.setDeviceMetricsOverride", width=size[0], height=size[1], deviceScaleFactor=1, mobile=False)
            cdp.call("Page.navigate", url=url)
            t_nav = time.monotonic()
            ready = False
            while time.monotonic() - t_nav < wait_s:
                res = cdp.call("Runtime.evaluate", expression=READY_JS, returnByValue=True)
                if res.get("result", {}).get("value"):
                    ready = True
                    break
                time.sleep(2)
            t_ready = time.monotonic() - t_nav
            if on_ready is not None:
                on_ready(cdp)
            t_settle = time.monotonic()
            Path(out).write_bytes(_settled_png(cdp, settle_s, settled))
            return {"ready": ready, "ready_s": t_ready, "settled_s": time.monotonic() - t_settle, "total_s": time.monotonic() - t0}
        finally:
            _stop_group(proc)


def _stop_group(proc: subprocess.Popen) -> None:
    """End chromium and every process it started (its own process group: zygote, GPU, renderers)."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout=10)
            break
        except subprocess.TimeoutExpired:
            continue
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)  # children that outlived the main process


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("url")
    ap.add_argument("out", type=Path)
    ap.add_argument("--wait-s", type=float, default=150.0)
    ap.add_argument("--settle-s", type=float, default=20.0)
    ap.add_argument("--size", default="1600x1000")
    a = ap.parse_args()
    w, h = (int(x) for x in a.size.split("x"))
    info = screenshot(a.url, a.out, a.wait_s, a.settle_s, (w, h))
    print(json.dumps(info))
    return 0 if info["ready"] else 1


if __name__ == "__main__":
    sys.exit(main())
