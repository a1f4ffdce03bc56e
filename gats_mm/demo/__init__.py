"""The gats-mm web demo: text -> image -> caption with one bimodal model (Gradio Blocks).

Tab "Text -> image -> caption": a prompt becomes images, streamed as each MaskGIT iteration
decodes them (each sample drawn a few times; the model keeps the candidate it reads its prompt in
best, :func:`gats_mm.inference.text_to_image.choose`); the same model then captions them, and
each caption is compared with the prompt (both parsed by the world's grammar). "Use the caption
as the prompt" closes the loop. Tab "Caption an image": upload a PNG or JPEG and read the model's
caption.

Every model call goes through :class:`gats_mm.inference.loop.Loop`; this file is the page and its
handlers only. Run it with ``gats-mm demo`` (or, from a checkout, ``python app/demo.py``: the same
flags). Gradio is the ``demo`` extra: ``pip install "gats-mm[demo]"``.
"""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")  # the demo never calls out

import gradio as gr
import numpy as np

from gats_mm.inference.loop import MAX_SAMPLES, Loop, compare
from gats_mm.inference.text_to_image import (
    DEFAULT_CANDIDATES,
    DEFAULT_GUIDANCE,
    DEFAULT_TEMPERATURE,
    MAX_CANDIDATES,
    MAX_ITERATIONS,
    MAX_PROMPT_CHARACTERS,
    tile,
)
from gats_mm.world.language import read
from gats_mm.world.splits import HELDOUT_COMBOS

EXAMPLES = [
    "An image of a red star in the top left corner.",
    "An image of a blue cube in the center.",
    "An image of a green moon at the bottom right.",
    "An image of a yellow star in the top right corner and a purple triangle in the bottom left corner.",
]


def example_label(prompt: str) -> str:
    """The prompt, and which of its colour x shape combinations no training image holds."""
    held = [f"{color} {shape}" for color, shape, _ in read(prompt) or () if (color, shape) in HELDOUT_COMBOS]
    return f"{prompt} (held out: no training image shows a {' or a '.join(held)})" if held else prompt


EXAMPLE_LABELS = [example_label(prompt) for prompt in EXAMPLES]
# Renders of held-out test scenes, shipped inside the package (and so inside its wheel).
EXAMPLE_IMAGES = sorted(str(path) for path in (Path(__file__).parent / "examples").glob("*.png"))
SCALE = 4  # each 64px image shown 4x, nearest neighbour
MAX_UPLOAD = "10mb"
UNSURE = "(the grammar cannot parse this caption: the model is unsure, do not trust it)"


class Handlers:
    """The page's event handlers over one :class:`Loop`; callable without a server (tests)."""

    def __init__(self, loop: Loop):
        self.loop = loop

    def generate(
        self,
        prompt: str,
        iterations: float,
        guidance: float,
        seed: float,
        samples: float,
        candidates: float = DEFAULT_CANDIDATES,
        temperature: float = DEFAULT_TEMPERATURE,
        progress: gr.Progress = gr.Progress(),  # noqa: B008 (Gradio's way to ask for a progress bar)
    ):
        """Yield (picture, caption, verdict) after every MaskGIT iteration (every candidate
        drawing shown); the chosen drawings, their captions and the verdict arrive last. The
        caption box holds the first sample's."""
        iterations, samples, candidates = int(iterations), int(samples), int(candidates)
        of = f" ({candidates} candidates per sample)" if candidates > 1 else ""
        try:
            stream = self.loop.generate(
                prompt, iterations, float(guidance), int(seed), samples, candidates, float(temperature)
            )
            for done, images in stream:
                progress((done, iterations), desc="MaskGIT iteration")
                if done < iterations:
                    yield tile(images, SCALE), "", f"decoding: iteration {done} of {iterations}{of}"
            progress((iterations, iterations), desc="captioning")
            captions = self.loop.caption(images)
        except ValueError as error:
            raise _refused(str(error)) from None
        yield tile(images, SCALE), captions[0].text, _verdicts(prompt, [c.text for c in captions])

    def caption_upload(self, path: str | None) -> tuple[np.ndarray, str]:
        """(the model's view of the image, enlarged; its caption) for an uploaded file."""
        if path is None:
            raise _refused("upload a PNG or JPEG first")
        try:
            image = self.loop.read_image(path)
        except ValueError as error:
            raise _refused(str(error).replace(str(path), "the upload")) from None
        caption = self.loop.caption(image[None])[0]
        return tile(image[None], SCALE), caption.text if caption.parses else f"{caption.text} {UNSURE}"

    @staticmethod
    def next_prompt(caption: str) -> str:
        """The caption as the next prompt (closing the loop)."""
        if not caption.strip():
            raise _refused("generate an image first: there is no caption to use")
        return caption


def _refused(message: str) -> gr.Error:
    """A user's mistake: shown in the page, not logged as a server fault."""
    return gr.Error(message, print_exception=False)


def _verdicts(prompt: str, captions: list[str]) -> str:
    if len(captions) == 1:
        return compare(prompt, captions[0]).describe()
    return "\n".join(f"{k + 1}. {text} — {compare(prompt, text).describe()}" for k, text in enumerate(captions))


def build(loop: Loop) -> gr.Blocks:
    """The page. Model events share one concurrency group, ``model``, limited by ``queue``."""
    handlers = Handlers(loop)
    with gr.Blocks(title="gats-mm: text -> image -> caption") as page:
        gr.Markdown(
            "# GATS: text → image → caption\n"
            "One bimodal model: a frozen language model and a frozen vision transformer joined by "
            "GATS (Zolna et al., 2024). It draws the tabletop scene a prompt describes, then "
            "captions what it drew."
        )
        with gr.Tab("Text → image → caption"):
            with gr.Row():
                with gr.Column():
                    prompt = gr.Textbox(label="Prompt", value=EXAMPLES[0], max_length=MAX_PROMPT_CHARACTERS, lines=2)
                    gr.Examples(EXAMPLES, inputs=prompt, label="Examples", example_labels=EXAMPLE_LABELS)
                    with gr.Accordion("Controls", open=True):
                        iterations = gr.Slider(1, MAX_ITERATIONS, value=8, step=1, label="MaskGIT iterations")
                        guidance = gr.Slider(0, 10, value=DEFAULT_GUIDANCE, step=0.5, label="Guidance λ")
                        seed = gr.Number(value=0, precision=0, label="Seed")
                        samples = gr.Slider(1, MAX_SAMPLES, value=1, step=1, label="Samples")
                        candidates = gr.Slider(
                            1,
                            MAX_CANDIDATES,
                            value=DEFAULT_CANDIDATES,
                            step=1,
                            label="Candidates per sample (the model keeps the one it reads its prompt in best)",
                        )
                        temperature = gr.Slider(
                            0,
                            2,
                            value=DEFAULT_TEMPERATURE,
                            step=0.1,
                            label="Sampling temperature (0: the likeliest codes)",
                        )
                    run = gr.Button("Generate", variant="primary")
                with gr.Column():
                    picture = gr.Image(
                        label="Generated image",
                        type="numpy",
                        format="png",
                        interactive=False,
                        buttons=["download", "fullscreen"],
                    )
                    caption = gr.Textbox(label="The model's caption of it", interactive=False, elem_id="caption")
                    verdict = gr.Markdown(label="Caption vs prompt")
                    again = gr.Button("Use the caption as the prompt")
            controls = [prompt, iterations, guidance, seed, samples, candidates, temperature]
            outputs = [picture, caption, verdict]
            run.click(handlers.generate, controls, outputs, api_name="generate", concurrency_id="model")
            prompt.submit(handlers.generate, controls, outputs, api_name=False, concurrency_id="model")
            # A newcomer sees the loop run once, on the first example, as the page opens.
            page.load(handlers.generate, controls, outputs, api_name=False, concurrency_id="model")
            again.click(handlers.next_prompt, caption, prompt, api_name="loop").then(
                handlers.generate, controls, outputs, api_name=False, concurrency_id="model"
            )
        with gr.Tab("Caption an image"):
            with gr.Row():
                upload = gr.File(label="PNG or JPEG", file_types=["image"], type="filepath")
                with gr.Column():
                    seen = gr.Image(label="What the model sees (64 x 64)", interactive=False)
                    written = gr.Textbox(label="Caption", interactive=False)
            gr.Examples(EXAMPLE_IMAGES, inputs=upload, label="Renders of held-out test scenes")
            describe = gr.Button("Caption", variant="primary")
            describe.click(handlers.caption_upload, upload, [seen, written], api_name="caption", concurrency_id="model")
    return page


def serve(loop: Loop, host: str = "127.0.0.1", port: int = 7860, concurrency: int = 1, block: bool = True) -> gr.Blocks:
    """Queue the page's requests (at most ``concurrency`` on the model at once) and serve it."""
    page = build(loop).queue(default_concurrency_limit=concurrency, max_size=64)
    page.launch(
        server_name=host,
        server_port=port,
        max_file_size=MAX_UPLOAD,
        prevent_thread_lock=not block,
        show_error=True,
        quiet=not block,
        footer_links=["api"],
    )
    return page
