"""The web demo (gats_mm.demo): its handlers called directly, the app served on a free
local port and driven through gradio_client, and the page rendered in headless Chromium."""

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request

os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")  # as gats_mm.demo: the tests never call out

import gradio as gr
import numpy as np
import pytest
from gradio_client import Client, handle_file
from helpers import USER_FILES, saved
from PIL import Image

import gats_mm.demo
from gats_mm.evaluate.caption import read
from gats_mm.inference.loop import Loop, compare
from gats_mm.inference.text_to_image import DEFAULT_TEMPERATURE, generate_images, tile
from gats_mm.paths import DEFAULT_BIMODAL, DEFAULT_VQ

PROMPT = "An image of a red star in the top left corner."
HEADLESS = ["chromium", "--headless", "--no-sandbox", "--disable-gpu"]


@pytest.fixture(scope="module")
def app():
    return gats_mm.demo


@pytest.fixture(scope="module")
def loop():
    return Loop.from_pretrained(DEFAULT_BIMODAL, DEFAULT_VQ)


def no_progress(*args, **kwargs):
    pass


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_generation_streams_each_iteration_then_captions(app, loop):
    handlers = app.Handlers(loop)
    frames = list(handlers.generate(PROMPT, 3, 3.0, 7, 2, 2, progress=no_progress))
    assert len(frames) == 3  # iterations 1 and 2 partly decoded, then the result with its captions
    for picture, caption, verdict in frames[:-1]:  # both candidates of both samples while decoding
        assert picture.shape == (2 * 256 + 2, 2 * 256 + 2, 3) and caption == "" and "2 candidates" in verdict
    picture, caption, verdict = frames[-1]
    chosen = generate_images(
        loop.model, loop.vq, [PROMPT] * 2, 3, 3.0, 7, candidates=2, temperature=DEFAULT_TEMPERATURE
    )
    assert np.array_equal(picture, tile(chosen, app.SCALE))
    assert caption.startswith("An image of") and verdict.startswith("1. ")
    again = list(handlers.generate(PROMPT, 3, 3.0, 7, 2, 2, progress=no_progress))[-1]
    assert np.array_equal(again[0], picture) and again[1] == caption  # same seed, same loop


def test_the_example_prompts_are_in_the_grammar(app):
    assert all(read(prompt) is not None for prompt in app.EXAMPLES)
    held = [label for label in app.EXAMPLE_LABELS if "held out" in label]
    assert held == ["An image of a red star in the top left corner. (held out: no training image shows a red star)"]


def test_caption_and_prompt_are_compared_as_parsed_scenes():
    assert compare(PROMPT, "an image of a red star at the top left.").matches
    assert compare(PROMPT, "An image of a red star in the bottom left corner.").matches is False
    assert compare(PROMPT, "An image of a red").matches is False
    assert compare("a photo of my cat", PROMPT).matches is None


@pytest.mark.parametrize(
    "prompt, iterations, samples, message",
    [
        ("", 8, 1, "empty"),
        ("   ", 8, 1, "empty"),
        ("An image of a red star. " * 4200, 8, 1, "characters"),
        (PROMPT, 0, 1, "iterations"),
        (PROMPT, 8, 17, "samples"),
    ],
)
def test_bad_generation_requests_get_a_message(app, loop, prompt, iterations, samples, message):
    with pytest.raises(gr.Error, match=message):
        list(app.Handlers(loop).generate(prompt, iterations, 3.0, 0, samples, 1, progress=no_progress))


@pytest.mark.parametrize("case", list(USER_FILES))
def test_uploads_are_captioned_or_refused_by_name(app, loop, tmp_path, case):
    make, message = USER_FILES[case]
    path = make(tmp_path)
    handlers = app.Handlers(loop)
    if message is None:
        seen, caption = handlers.caption_upload(str(path))
        assert seen.shape == (256, 256, 3) and caption.startswith("An image of")
    else:
        with pytest.raises(gr.Error, match=message) as error:
            handlers.caption_upload(str(path))
        assert str(tmp_path) not in str(error.value)  # the server's paths stay on the server


def test_the_shipped_example_images_get_captions_the_parser_accepts(app):
    """`gats-mm caption` on the renders the demo offers prints a caption of the world's grammar."""
    assert len(app.EXAMPLE_IMAGES) == 3
    result = subprocess.run(
        [sys.executable, "-m", "gats_mm.cli", "caption", *app.EXAMPLE_IMAGES], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    captions = [line.split(": ", 1)[1] for line in result.stdout.splitlines()]
    assert len(captions) == 3 and all(read(c) is not None for c in captions), captions


def test_the_loop_button_needs_a_caption(app, loop):
    with pytest.raises(gr.Error, match="generate an image first"):
        app.Handlers.next_prompt("")
    assert app.Handlers.next_prompt(PROMPT) == PROMPT


def test_served_app_generates_captions_loops_and_survives_bad_uploads(app, loop, tmp_path):
    port = free_port()
    page = app.serve(loop, port=port, block=False)
    try:
        client = Client(f"http://127.0.0.1:{port}/", verbose=False)
        picture, caption, verdict = client.predict(PROMPT, 2, 3.0, 0, 1, 2, 0.3, api_name="/generate")
        assert Image.open(picture).size == (256, 256) and caption.startswith("An image of") and verdict
        assert client.predict(caption, api_name="/loop") == caption

        text = USER_FILES["text file named .png"][0](tmp_path)
        with pytest.raises(Exception, match="not an image"):
            client.predict(handle_file(str(text)), api_name="/caption")
        huge = tmp_path / "huge.png"
        huge.write_bytes(b"\0" * (11 * 2**20))
        with pytest.raises(ValueError, match="exceeds the maximum file size"):  # the page's own limit
            client.predict(handle_file(str(huge)), api_name="/caption")
        good = saved(tmp_path / "good.png", Image.new("RGB", (100, 80), (200, 30, 30)))
        seen, written = client.predict(handle_file(str(good)), api_name="/caption")
        assert Image.open(seen).size == (256, 256) and written.startswith("An image of")

        jobs = [client.submit(PROMPT, 1, 3.0, seed, 1, 1, api_name="/generate") for seed in range(10)]
        results = [job.result(timeout=600) for job in jobs]
        assert len(results) == 10 and all(c.startswith("An image of") for _, c, _ in results)
    finally:
        page.close()


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is absent (.ci/run installs it)")
def test_the_page_renders_in_headless_chromium(tmp_path):
    """`gats-mm demo` as a user starts it, bound to 127.0.0.1; Chromium runs the page's script."""
    port = free_port()
    url = f"http://127.0.0.1:{port}/"
    log = (tmp_path / "demo.log").open("w")
    server = subprocess.Popen(
        [sys.executable, "-m", "gats_mm.cli", "demo", "--port", str(port)], stdout=log, stderr=subprocess.STDOUT
    )
    try:
        deadline = time.monotonic() + 180
        while True:
            try:
                urllib.request.urlopen(url, timeout=5)
                break
            except OSError:
                assert server.poll() is None, (tmp_path / "demo.log").read_text()
                assert time.monotonic() < deadline, "the demo did not start within 180 s"
                time.sleep(1)
        dom = subprocess.run(
            [*HEADLESS, "--virtual-time-budget=20000", "--dump-dom", url],
            capture_output=True,
            text=True,
            timeout=180,
        ).stdout
    finally:
        server.terminate()
        server.wait(timeout=30)
        log.close()
    assert f"Running on local URL:  {url.rstrip('/')}" in (tmp_path / "demo.log").read_text()
    for shown in (
        "Prompt",
        "Examples",
        "MaskGIT iterations",
        "Guidance",
        "Seed",
        "Samples",
        "Candidates per sample",
        "Generate",
        "Generated image",
        "The model's caption of it",
        "Use the caption as the prompt",
        "Caption an image",
    ):
        assert shown in dom, shown
