"""The demo as a new user runs it, with the live view on, rendered by a real viewer and saved as a PNG.

Runs ``edge-predict --config configs/cell.yaml`` (the shipped clip replayed; ``view.backend: auto`` picks
Rerun when ``pip install '.[rerun]'`` was done), opens Rerun's locally served web viewer in headless
Chromium (Debian's ``chromium``; software WebGL through SwiftShader) and captures the page over the
DevTools protocol (``websockets``, no other dependency).

    .venv/bin/pip install -e '.[rerun,test]' && apt-get install -y chromium
    .venv/bin/python -m bench.screenshot --out bench/figures/live_view.png

Prints how long the viewer took to show data. Nothing here is timed as a benchmark.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from bench.cells import ROOT, edge_predict

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--use-angle=swiftshader",
                  "--enable-unsafe-swiftshader", "--use-gl=angle", "--ignore-gpu-blocklist"]


def wait_http(url: str, timeout: float) -> None:
    end = time.time() + timeout
    while time.time() < end:
        try:
            urllib.request.urlopen(url, timeout=1).read(1)
            return
        except OSError:
            time.sleep(0.3)
    raise TimeoutError(f"nothing answers at {url}")


async def capture(devtools_ws: str, url: str, out: Path, waits: list[float]) -> list[Path]:
    import websockets

    shots = []
    async with websockets.connect(devtools_ws, max_size=64 << 20) as ws:
        n = 0

        async def call(method: str, **params):
            nonlocal n
            n += 1
            await ws.send(json.dumps({"id": n, "method": method, "params": params}))
            while True:
                reply = json.loads(await ws.recv())
                if reply.get("id") == n:
                    return reply.get("result", reply)

        t0 = time.monotonic()
        await call("Page.navigate", url=url)
        for w in waits:
            await asyncio.sleep(max(0.0, w - (time.monotonic() - t0)))
            png = base64.b64decode((await call("Page.captureScreenshot", format="png"))["data"])
            path = out.with_name(f"{out.stem}-{int(w)}s{out.suffix}") if len(waits) > 1 else out
            path.write_bytes(png)
            shots.append(path)
            print(f"{time.monotonic() - t0:5.1f} s after opening the viewer: {path}", flush=True)
    return shots


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default=str(ROOT / "configs" / "cell.yaml"))
    p.add_argument("--out", default=str(ROOT / "bench" / "figures" / "live_view.png"))
    p.add_argument("--warm", type=float, default=8.0, help="seconds of demo before the viewer opens")
    p.add_argument("--waits", default="40", help="seconds after opening to capture, comma-separated")
    p.add_argument("--size", default="1400,800")
    args = p.parse_args(argv)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        sys.exit("needs Debian's chromium: apt-get install -y chromium")
    try:
        import rerun  # noqa: F401
    except ImportError:
        sys.exit("needs the rerun extra: pip install -e '.[rerun]'")
    tmp = Path(tempfile.mkdtemp(prefix="screenshot-"))
    demo = edge_predict(args.config, "--recordings", str(tmp / "rec"), stdout=subprocess.PIPE,
                        stderr=subprocess.STDOUT, text=True)
    browser, status = None, []
    try:
        viewer_url = None
        for line in demo.stdout:
            sys.stdout.write(line)
            if "live view (rerun):" in line:
                viewer_url = line.rsplit(" ", 1)[1].strip()
                break
        if viewer_url is None:
            sys.exit("the demo did not start a Rerun live view (is view.backend auto or rerun?)")
        import threading  # the demo's log goes on: drained (a full pipe would block it), its last status line kept

        def drain():
            for line in demo.stdout:
                if " edge: in " in line:
                    status[:] = [line.strip()]

        threading.Thread(target=drain, daemon=True).start()
        wait_http(viewer_url.split("?")[0], 30)
        time.sleep(args.warm)
        browser = subprocess.Popen([chromium, *CHROMIUM_FLAGS, f"--user-data-dir={tmp / 'profile'}",
                                    f"--window-size={args.size}", "--remote-debugging-port=9333", "about:blank"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_http("http://127.0.0.1:9333/json/version", 30)
        tabs = json.load(urllib.request.urlopen("http://127.0.0.1:9333/json/list"))
        page = next(t for t in tabs if t["type"] == "page")["webSocketDebuggerUrl"]
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        asyncio.run(capture(page, viewer_url, out, [float(w) for w in args.waits.split(",")]))
        print(f"the demo's status while the viewer rendered: {status[0] if status else 'none yet'}")
    finally:
        if browser is not None:
            browser.terminate()
            browser.wait(10)
        demo.terminate()
        demo.wait(30)
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
