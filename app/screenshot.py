"""Screenshot a running demo page in headless Chromium once the page's first loop has finished.

    gats-mm demo --port 7860 &
    python app/screenshot.py http://127.0.0.1:7860/ -o docs/demo.png

Chromium's own ``--screenshot`` fires on its virtual clock, before the server answers; this
drives the browser over the DevTools protocol instead (``websockets``, which gradio_client
installs) and waits, in real time, until the caption box is filled.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import websockets

READY = "(document.querySelector('#caption textarea') || {value: ''}).value.length > 0"


async def _capture(ws_url: str, url: str, width: int, height: int, timeout: float) -> bytes:
    async with websockets.connect(ws_url, max_size=None) as browser:
        counter = 0

        async def call(method: str, session: str | None = None, **params):
            nonlocal counter
            counter += 1
            message = {"id": counter, "method": method, "params": params}
            if session:
                message["sessionId"] = session
            await browser.send(json.dumps(message))
            while True:
                reply = json.loads(await browser.recv())
                if reply.get("id") == counter:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply["result"]

        target = (await call("Target.createTarget", url="about:blank"))["targetId"]
        session = (await call("Target.attachToTarget", targetId=target, flatten=True))["sessionId"]
        await call(
            "Emulation.setDeviceMetricsOverride", session, width=width, height=height, deviceScaleFactor=1, mobile=False
        )
        await call("Page.navigate", session, url=url)
        deadline = time.monotonic() + timeout
        while True:
            done = await call("Runtime.evaluate", session, expression=READY, returnByValue=True)
            if done["result"].get("value"):
                break
            if time.monotonic() > deadline:
                raise TimeoutError(f"the page's caption did not appear within {timeout:g} s")
            await asyncio.sleep(0.5)
        await asyncio.sleep(1.0)  # let the last frame paint
        return base64.b64decode((await call("Page.captureScreenshot", session, format="png"))["data"])


def screenshot(url: str, out: Path, width: int = 1280, height: int = 960, timeout: float = 120.0) -> Path:
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise SystemExit("screenshot: chromium is not installed (Debian: apt-get install chromium)")
    # Chromium's helper processes may still write to the profile as it closes: leave what they
    # leave rather than lose the screenshot to a failed clean-up.
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as profile:
        process = subprocess.Popen(
            [
                chromium,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--remote-debugging-port=0",
                f"--user-data-dir={profile}",
            ],
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            for line in process.stderr:
                found = re.search(r"DevTools listening on (ws://\S+)", line)
                if found:
                    break
            else:
                raise SystemExit("screenshot: chromium exited before opening its DevTools port")
            png = asyncio.run(_capture(found.group(1), url, width, height, timeout))
        finally:
            process.terminate()
            process.wait()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png)
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("url", help="the demo's address, e.g. http://127.0.0.1:7860/")
    parser.add_argument("-o", "--out", type=Path, required=True, help="PNG file")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the caption (default 120)")
    args = parser.parse_args()
    print(f"screenshot saved to {screenshot(args.url, args.out, timeout=args.timeout)}")
