"""The text -> image -> caption loop of one bimodal model (paper section 5.1), as the demo runs it.

:class:`Loop` holds a model and its VQ tokenizer and offers what a front end needs: streamed
MaskGIT generation (the partly decoded samples after every iteration), captions of generated or
uploaded images, and the comparison of a caption with its prompt, both parsed by the world's
grammar (``world.language.parse``). It checks every user-supplied value and raises
``ValueError`` with a message fit to show a user; it holds no UI code.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gats_mm.inference.captioning import CaptionResult
from gats_mm.inference.pipelines import Captioner, resolve_device
from gats_mm.inference.text_to_image import (
    DEFAULT_CANDIDATES,
    DEFAULT_GUIDANCE,
    DEFAULT_TEMPERATURE,
    check_generation,
    generate_images,
)
from gats_mm.models.bimodal import Bimodal, load_model
from gats_mm.models.vq import VQTokenizer
from gats_mm.world.language import read

MAX_SAMPLES = 16


@dataclass(frozen=True)
class Match:
    """How a caption compares with its prompt: ``matches`` is None when the prompt does not parse
    (it is outside the world's grammar, so there is no scene to compare with)."""

    matches: bool | None
    prompt_scene: list[tuple[str, str, str]] | None
    caption_scene: list[tuple[str, str, str]] | None

    def describe(self) -> str:
        """One line for a person: the verdict and, on a mismatch, both parsed scenes."""
        if self.matches is None:
            return "the prompt is outside the world's grammar: no scene to compare the caption with"
        if self.matches:
            return "match: the caption names the prompt's blocks, colours, shapes and cells"
        said = "does not parse" if self.caption_scene is None else _scene_text(self.caption_scene)
        return f"no match: the prompt says {_scene_text(self.prompt_scene)}; the caption {said}"


def compare(prompt: str, caption: str) -> Match:
    """Parse both texts and compare the scenes (the same blocks, colours, shapes and cells)."""
    asked, said = read(prompt), read(caption)
    return Match(None if asked is None else said == asked, asked, said)


def _scene_text(scene: list[tuple[str, str, str]]) -> str:
    return "; ".join(f"{color} {shape} in the {cell}" for color, shape, cell in scene) or "no block"


class Loop:
    """A bimodal model and its VQ tokenizer, ready to generate, caption and compare.

    Args:
        model: a :class:`Bimodal` (it must caption as well as generate).
        vq: the VQ tokenizer whose codes the model reads and writes.
    """

    def __init__(self, model: Bimodal, vq: VQTokenizer):
        if not isinstance(model, Bimodal):
            raise ValueError(f"the demo needs a bimodal checkpoint (it captions); got a {model.kind} one")
        self.captioner = Captioner(model, vq)
        self.model, self.vq = self.captioner.model, self.captioner.vq

    @classmethod
    def from_pretrained(cls, checkpoint: str | Path, vq: str | Path, device: str | torch.device | None = None) -> Loop:
        """The bimodal model and VQ tokenizer in these folders, on ``device`` (default: CUDA when
        present, else the CPU)."""
        device = resolve_device(device)
        return cls(load_model(checkpoint).to(device), VQTokenizer.from_pretrained(vq).to(device))

    def generate(
        self,
        prompt: str,
        iterations: int = 8,
        guidance: float = DEFAULT_GUIDANCE,
        seed: int = 0,
        samples: int = 1,
        candidates: int = DEFAULT_CANDIDATES,
        temperature: float = DEFAULT_TEMPERATURE,
    ) -> Iterator[tuple[int, np.ndarray]]:
        """Yield (iteration, images uint8 [samples * candidates, H, W, 3], every candidate of
        each sample in a row) after each MaskGIT iteration, then (iterations, the finished images
        [samples, H, W, 3], the candidate the model reads its prompt in best for each) once more:
        the last item is the result. Masked codes are drawn as code 0 decodes. The same
        arguments give the same images. ``temperature``: the image codes' sampling temperature."""
        check_generation(iterations, guidance, candidates, temperature)
        if int(samples) != samples or not 1 <= samples <= MAX_SAMPLES:
            raise ValueError(f"samples must be a whole number in 1..{MAX_SAMPLES}")
        # Generation runs in a worker thread; its per-iteration callback feeds this generator.
        events: queue.Queue = queue.Queue()

        def work() -> None:
            try:
                images = generate_images(
                    self.model,
                    self.vq,
                    [prompt] * samples,
                    iterations,
                    guidance,
                    seed,
                    batch_size=samples * candidates,
                    on_iteration=lambda partial: events.put(("partial", partial)),
                    candidates=candidates,
                    temperature=temperature,
                )
                events.put(("done", images))
            except BaseException as error:  # handed to the consumer and raised there
                events.put(("error", error))

        worker = threading.Thread(target=work, daemon=True)
        worker.start()
        iteration = 0
        while True:
            kind, value = events.get()
            if kind == "error":
                worker.join()
                raise value
            if kind == "done":
                worker.join()
                yield iterations, value
                return
            iteration += 1
            yield iteration, value

    def caption(self, images: np.ndarray, max_tokens: int = 64) -> list[CaptionResult]:
        """Greedy captions of uint8 images [B, H, W, 3] at the tokenizer's size."""
        return self.captioner(list(images), max_tokens=max_tokens, details=True)

    def read_image(self, path: str | Path) -> np.ndarray:
        """A user's image file as the model's input uint8 [H, W, 3]; ``images.ImageError``
        (a ``ValueError``) names what is wrong with a file that is not one."""
        return self.captioner.read(path)
