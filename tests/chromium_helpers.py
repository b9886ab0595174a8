"""Headless Chromium (Debian's `chromium`) driven over the DevTools protocol with `websockets`:
open a page, wait for it to load, read the DOM (every image's naturalWidth, the page's text)
and take a screenshot."""
from __future__ import annotations

import asyncio
import base64
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars"]


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    assert exe, "Debian's chromium is not installed (.ci/run installs it: apt-get install chromium)"
    return exe


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _cdp(ws_url: str, page_url: str, screenshot: Path, width: int, height: int) -> dict:
    import websockets

    async with websockets.connect(ws_url, max_size=None) as ws:
        counter = 0

        async def call(method: str, **params):
            nonlocal counter
            counter += 1
            my = counter
            await ws.send(json.dumps({"id": my, "method": method, "params": params}))
            while True:
                msg = json.loads(await ws.recv())
                if msg.get("id") == my:
                    if "error" in msg:
                        raise RuntimeError(f"{method}: {msg['error']}")
                    return msg.get("result", {})

        await call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
        await call("Page.enable")
        await call("Page.navigate", url=page_url)
        deadline = time.monotonic() + 30
        state = ""
        while time.monotonic() < deadline:
            state = (await call("Runtime.evaluate", expression="document.readyState", returnByValue=True))["result"]["value"]
            if state == "complete":
                break
            await asyncio.sleep(0.2)
        assert state == "complete", f"page did not load: readyState {state!r}"
        expr = ("JSON.stringify({images: Array.from(document.images).map(i => ({alt: i.alt, complete: i.complete, "
                "naturalWidth: i.naturalWidth, naturalHeight: i.naturalHeight})), text: document.body.innerText, "
                "title: document.title, height: document.documentElement.scrollHeight})")
        info = json.loads((await call("Runtime.evaluate", expression=expr, returnByValue=True))["result"]["value"])
        # the whole page in one picture
        await call("Emulation.setDeviceMetricsOverride", width=width, height=min(max(height, info["height"]), 8000),
                   deviceScaleFactor=1, mobile=False)
        shot = await call("Page.captureScreenshot", format="png")
        screenshot.write_bytes(base64.b64decode(shot["data"]))
        return info


def inspect_page(path: Path, screenshot: Path, *, width: int = 1280, height: int = 1800) -> dict:
    """Load file://path in headless Chromium; return {"images": [...], "text", "title"}; save a PNG."""
    port = _free_port()
    with tempfile.TemporaryDirectory() as profile:
        proc = subprocess.Popen([chromium(), *FLAGS, f"--user-data-dir={profile}", f"--remote-debugging-port={port}",
                                 "--remote-debugging-address=127.0.0.1", "about:blank"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "HOME": profile})
        try:
            deadline = time.monotonic() + 60
            targets = None
            while time.monotonic() < deadline:
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                        targets = [t for t in json.load(r) if t.get("type") == "page"]
                    if targets:
                        break
                except OSError:
                    pass
                time.sleep(0.3)
            assert targets, "chromium did not open its DevTools port"
            return asyncio.run(_cdp(targets[0]["webSocketDebuggerUrl"], Path(path).resolve().as_uri(), screenshot,
                                    width, height))
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
