"""Ask a running demo for one image and its caption through gradio_client, as a user's client would.

    python .ci/demo_client.py http://127.0.0.1:7860/ --wait 900

Waits up to ``--wait`` seconds for the page to answer (the README's first command installs the
package before it serves), then calls the page's ``/generate`` and ``/caption`` endpoints and
checks what comes back. Exit 0 when both answered as they should, 1 otherwise.
"""

from __future__ import annotations

import argparse
import sys
import time
import urllib.request
from pathlib import Path

PROMPT = "An image of a blue cube in the center."


def wait_for(url: str, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while True:
        try:
            with urllib.request.urlopen(url, timeout=5) as response:
                if response.status == 200:
                    return
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise SystemExit(f"demo_client: {url} did not answer within {seconds:.0f} s")
        time.sleep(2)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("url", help="the demo's address, e.g. http://127.0.0.1:7860/")
    parser.add_argument("--image", type=Path, required=True, help="an image file to caption through the page")
    parser.add_argument("--wait", type=float, default=60.0, help="seconds to wait for the page (default 60)")
    args = parser.parse_args()
    wait_for(args.url, args.wait)

    from gradio_client import Client, handle_file
    from PIL import Image

    client = Client(args.url, verbose=False)
    start = time.perf_counter()
    picture, caption, verdict = client.predict(PROMPT, 8, 1.0, 0, 1, 4, 0.3, api_name="/generate")
    took = time.perf_counter() - start
    with Image.open(picture) as image:
        size = image.size
    print(f"/generate {PROMPT!r}: a {size[0]}x{size[1]} image in {took:.1f} s, captioned {caption!r} ({verdict})")
    _, written = client.predict(handle_file(str(args.image)), api_name="/caption")
    print(f"/caption {args.image.name}: {written!r}")
    failures = []
    if size != (256, 256):
        failures.append(f"the generated image is {size[0]}x{size[1]}, not 256x256")
    for name, text in (("/generate", caption), ("/caption", written)):
        if not text.startswith("An image of"):
            failures.append(f"{name} answered the caption {text!r}")
    for failure in failures:
        print(f"demo_client: {failure}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
