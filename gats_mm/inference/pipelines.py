"""The shipped models in three lines, in the style of ``transformers``' and ``diffusers'`` pipelines.

    from gats_mm.inference import Captioner, TextToImage
    images = TextToImage.from_pretrained()(["An image of a red cube in the center."])
    print(Captioner.from_pretrained()(images))

:class:`TextToImage` draws prompts by MaskGIT decoding through GATS (paper section 5.1);
:class:`Captioner` writes captions of images with the bimodal model. ``from_pretrained()`` with
no folder loads the shipped checkpoint (``checkpoints/tiny/``); ``device`` defaults to CUDA when
present, else the CPU. The command line and the demo run through these two classes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from gats_mm.images import as_model_input, load_image
from gats_mm.inference.captioning import MAX_CAPTION_TOKENS, CaptionResult, caption_images
from gats_mm.inference.text_to_image import (
    DEFAULT_CANDIDATES,
    DEFAULT_GUIDANCE,
    DEFAULT_TEMPERATURE,
    check_generation,
    generate_images,
)
from gats_mm.models.bimodal import Bimodal, load_model
from gats_mm.models.vit import ViT
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_BIMODAL, DEFAULT_VIT, DEFAULT_VQ

ImageInput = str | Path | Image.Image | np.ndarray


def default_device() -> torch.device:
    """CUDA when a GPU is present, else the CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``device`` as a ``torch.device`` (None: :func:`default_device`); a ``ValueError`` for a name
    torch does not know or a GPU this machine does not have."""
    if device is None:
        return default_device()
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"unknown device {device!r}; expected e.g. cpu, cuda or cuda:1") from None
    if device.type == "cuda" and (not torch.cuda.is_available() or (device.index or 0) >= torch.cuda.device_count()):
        raise ValueError(f"device {device} asked for, but this machine has no such CUDA device")
    if device.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"device {device} is not supported; use cpu or cuda")
    return device


class _Pipeline:
    """A model and the VQ tokenizer whose codes it reads or writes, loaded together."""

    default_checkpoint: Path

    def __init__(self, model: ViT, vq: VQTokenizer):
        self.model, self.vq = model.eval(), vq.eval()

    @classmethod
    def from_pretrained(
        cls,
        checkpoint: str | Path | None = None,
        vq: str | Path | None = None,
        device: str | torch.device | None = None,
        **models: str | Path | None,
    ):
        """The model in ``checkpoint`` (default: the shipped one) and the VQ tokenizer in ``vq``
        (default: the shipped one), on ``device`` (default: :func:`default_device`). ``models``:
        the folders of the pipeline's other models by their argument's name (``reader=`` for
        :class:`TextToImage`); None leaves the argument at its default."""
        device = resolve_device(device)
        model = load_model(cls.default_checkpoint if checkpoint is None else checkpoint)
        others = {name: load_model(folder).to(device) for name, folder in models.items() if folder is not None}
        return cls(model.to(device), VQTokenizer.from_pretrained(DEFAULT_VQ if vq is None else vq).to(device), **others)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device


class TextToImage(_Pipeline):
    """Prompts -> images with a text-to-image model (a ViT or a bimodal checkpoint; by default
    the shipped ViT), each the drawing a bimodal reader reads its prompt in best of a few
    candidates (:func:`gats_mm.inference.text_to_image.choose`).

    Args:
        model: the :class:`ViT` (or :class:`Bimodal`) that draws.
        vq: the VQ tokenizer whose codes it writes (and the reader reads).
        reader: the :class:`Bimodal` that chooses among candidates (default: ``model`` when it is
            one; with a ViT and no reader, every prompt is drawn once); ``from_pretrained(reader=
            folder)`` loads it.
    """

    default_checkpoint = DEFAULT_VIT

    def __init__(self, model: ViT, vq: VQTokenizer, reader: Bimodal | None = None):
        super().__init__(model, vq)
        if reader is not None and not isinstance(reader, Bimodal):
            raise ValueError(f"the reader choosing among candidates must be a bimodal model; got a {reader.kind} one")
        self.reader = reader.eval() if reader is not None else model if isinstance(model, Bimodal) else None

    def __call__(
        self,
        prompt: str | Sequence[str],
        iterations: int = 8,
        guidance_scale: float = DEFAULT_GUIDANCE,
        seed: int = 0,
        candidates: int | None = None,
        temperature: float = DEFAULT_TEMPERATURE,
    ) -> Image.Image | list[Image.Image]:
        """One 64 x 64 RGB image per prompt: an image for a string, a list for a list. The same
        prompts, settings and seed give the same images on the same device. ``candidates``:
        drawings per prompt the reader chooses among (default ``DEFAULT_CANDIDATES`` with a
        reader, else 1); ``temperature``: the image codes' sampling temperature (0: the likeliest
        code; 1: the model's own distribution)."""
        if candidates is None:
            candidates = 1 if self.reader is None else DEFAULT_CANDIDATES
        check_generation(iterations, guidance_scale, candidates, temperature)
        prompts = [prompt] if isinstance(prompt, str) else list(prompt)
        if not prompts:
            raise ValueError("no prompt given")
        images = generate_images(
            self.model, self.vq, prompts, iterations, guidance_scale, seed, candidates=candidates, reader=self.reader,
            temperature=temperature,
        )  # fmt: skip
        pictures = [Image.fromarray(image) for image in images]
        return pictures[0] if isinstance(prompt, str) else pictures


class Captioner(_Pipeline):
    """Images -> captions with a bimodal model (greedy by default; by default the shipped one).

    Args:
        model: the :class:`Bimodal` that captions.
        vq: the VQ tokenizer whose codes it reads.
    """

    default_checkpoint = DEFAULT_BIMODAL

    def __init__(self, model: Bimodal, vq: VQTokenizer):
        if not isinstance(model, Bimodal):
            raise ValueError(f"captioning needs a bimodal checkpoint; got a {model.kind} one")
        super().__init__(model, vq)

    def read(self, image: ImageInput) -> np.ndarray:
        """One image as the model's input, uint8 [H, W, 3] at the tokenizer's size: a file path
        (``images.load_image``), a PIL image or an array [H, W(, C)] (``images.as_model_input``)."""
        size = self.vq.config.image_size
        if isinstance(image, str | Path):
            return load_image(image, size)
        return as_model_input(image, size)

    def __call__(
        self,
        images: ImageInput | Sequence[ImageInput],
        max_tokens: int = 64,
        temperature: float = 0.0,
        top_k: int | None = None,
        seed: int = 0,
        details: bool = False,
    ) -> str | list[str] | CaptionResult | list[CaptionResult]:
        """Captions: one for a single image (a path, a PIL image, an array [H, W, C]), a list for a
        list or a batch array [B, H, W, C]. ``details``: :class:`CaptionResult` (the text, its
        tokens and their log-probabilities, and whether the world's grammar parses it) instead of
        the text alone."""
        if not 1 <= max_tokens <= MAX_CAPTION_TOKENS:
            raise ValueError(f"max_tokens must lie in 1..{MAX_CAPTION_TOKENS}")
        if temperature < 0 or (top_k is not None and top_k < 1):
            raise ValueError("temperature must be >= 0 and top_k >= 1")
        single = isinstance(images, str | Path | Image.Image) or (isinstance(images, np.ndarray) and images.ndim < 4)
        batch = [images] if single else list(images)
        if not batch:
            raise ValueError("no image given")
        pixels = np.stack([self.read(image) for image in batch])
        results = caption_images(
            self.model, self.vq, pixels, max_tokens=max_tokens, temperature=temperature, top_k=top_k, seed=seed
        )
        out = results if details else [r.text for r in results]
        return out[0] if single else out
