"""``gats-mm demo``: the web demo of the loop, text -> image -> caption (:mod:`gats_mm.demo`)."""

from __future__ import annotations

import argparse
import os

from gats_mm.cli.common import caption_arguments, load
from gats_mm.flags import POSITIVE, ranged, with_example


def add(commands) -> None:
    demo = commands.add_parser(
        "demo",
        help="the web demo: text -> image -> caption, and caption an upload",
        **with_example("gats-mm demo --host 127.0.0.1 --port 7860"),
    )
    caption_arguments(demo)
    demo.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    demo.add_argument(
        "--port",
        type=ranged(int, 1, 65535),
        default=os.environ.get("GRADIO_SERVER_PORT", "7860"),
        help="port (default 7860, or $GRADIO_SERVER_PORT, Gradio's variable, where set)",
    )
    demo.add_argument("--concurrency", type=POSITIVE, default=1, help="requests on the model at once (default 1)")
    demo.set_defaults(handler=_demo)


def _demo(args: argparse.Namespace) -> None:
    try:
        from gats_mm.demo import serve
    except ModuleNotFoundError as error:
        if error.name != "gradio":
            raise
        raise ImportError('the demo needs Gradio: pip install "gats-mm[demo]"') from None
    from gats_mm.inference.loop import Loop

    model, vq = load(args, captions=True)
    serve(Loop(model, vq), args.host, args.port, args.concurrency)
