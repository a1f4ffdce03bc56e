"""The paper's ViT (section 5.2): a frozen language model and a vision transformer over VQ image
codes, joined by a small GATS and trained for text-to-image generation with the MaskGIT loss.

Streams. The caption is the ``text`` stream, one step per token when our causal LM reads it, all
at one step when MiniLM does (``language="minilm"``, :mod:`gats_mm.models.languages`); the image is
the ``image`` stream, all of its codes at one step after the caption (the vision model attends
over the whole image at once, as MaskGIT needs). By default GATS steers only the image: the loss
is on the image alone, and the text tokens come before the image, so their gathered sets never
hold it (``docs/decisions.md``). ``vit_gats(steer_text=True)`` lets it write into the caption
too, still from the caption alone, which is how the shipped ViT reads the colour word (GATS
spreads it over the tokens after it; ``docs/text_to_image.md``). The vision model's input
vocabulary is the VQ codebook plus one ``[MASK]`` id; its logits come through its own (tied)
embedding matrix.

Dropping the caption from GATS (``drop``) is the unconditional model of classifier-free guidance
(section 3.1). Generation runs the prompt through the frozen LM once, in a :class:`Session`, and
re-evaluates the uncommitted image step once per MaskGIT iteration.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import torch
from torch import Tensor, nn

from gats_mm.core.checkpoint import CheckpointError, Pretrained, find_referenced, reference, weights_sha256
from gats_mm.core.compose import Composite
from gats_mm.core.gats import GATS, Modality
from gats_mm.core.maskgit import decode, guided_logits
from gats_mm.core.transformer import Transformer
from gats_mm.models.languages import LANGUAGES, ReadsText, check, minilm_component
from gats_mm.paths import DEFAULT_LM

CODEBOOK = 512  # VQ codes 0..511 (gats_mm.models.vq's codebook); the vision model's [MASK] id follows them
MASK_CODE = CODEBOOK
TEXT, IMAGE = "text", "image"


def vision_model(
    width: int = 128, depth: int = 4, heads: int = 4, grid: int = 16, mlp_width: int | None = None
) -> Transformer:
    """A vision transformer over VQ codes plus ``[MASK]`` (vocabulary 513), trained from scratch,
    with fixed 2-D positions of a frame's ``grid`` x ``grid`` codes (a ViT's patch positions)."""
    return Transformer(
        vocab_size=CODEBOOK + 1, width=width, depth=depth, heads=heads, mlp_width=mlp_width, patch_grid=grid
    )


def vit_gats(
    text_width: int,
    image_width: int,
    depth: int = 2,
    width: int = 64,
    heads: int = 4,
    text_context: int = 64,
    image_tokens: int = 256,
    steer_text: bool = False,
    mlp_width: int | None = None,
    image_grid: int | None = None,
) -> GATS:
    """A GATS over (text, image). Every image query gathers the whole image and the last
    ``text_context`` caption tokens; the image is steered, the text only when ``steer_text``.
    ``image_grid`` (the image's side in patches) starts the image's recency embedding at the
    patches' positions (:func:`gats_mm.core.gats.recency_init`); None keeps the N(0, 0.02) start
    the shipped ViT was trained from."""
    return GATS(
        [
            Modality(TEXT, width=text_width, context=text_context, steered=steer_text),
            Modality(IMAGE, width=image_width, context=image_tokens, steered=True, grid=image_grid),
        ],
        depth=depth,
        width=width,
        heads=heads,
        mlp_width=mlp_width,
    )


class ViT(Pretrained, ReadsText, nn.Module):
    """Frozen LM + vision model + GATS (section 5.2). ``self.model`` is the :class:`Composite`.

    Args:
        lm: the pretrained language model (frozen here). vision: the vision model (trained).
        gats: a GATS over ``text`` and ``image`` (see :func:`vit_gats`).
        lm_path: where ``lm`` was loaded from, recorded in the checkpoint (with its hash).
        language: which language model ``lm`` is (:data:`gats_mm.models.languages.LANGUAGES`): "lm",
            ours, or "minilm", MiniLM wrapped by :func:`gats_mm.models.hf.wrap` (no ``lm_path``: the
            checkpoint names it).
    """

    kind = "vit"  # the checkpoint kind this class saves and loads
    frozen = (TEXT,)  # the components it never trains

    def __init__(
        self,
        lm: nn.Module,
        vision: Transformer,
        gats: GATS,
        lm_path: str | Path | None = None,
        language: str = "lm",
    ):
        super().__init__()
        self.language = check(language)
        self.model = Composite({TEXT: lm, IMAGE: vision}, gats, placement="paper", frozen=self.frozen)
        self.lm_path = Path(lm_path) if lm_path is not None else None
        self.image_tokens = gats.modalities[IMAGE].context

    @property
    def lm(self) -> nn.Module:
        return self.model.components[TEXT]

    @property
    def vision(self) -> Transformer:
        return self.model.components[IMAGE]

    @property
    def gats(self) -> GATS:
        return self.model.gats

    def image_logits(self, hidden: Tensor) -> Tensor:
        """Final image hidden states [B, N, D] -> logits over the codebook [B, N, 512] (the
        ``[MASK]`` row of the tied embedding is never a prediction)."""
        return hidden @ self.vision.tokens.weight[:CODEBOOK].T

    def forward(self, text: Tensor, text_mask: Tensor, image: Tensor, drop: Tensor | None = None) -> Tensor:
        """Parallel pass, caption then image. text, text_mask: [B, L] ids and bool; image: [B, N]
        codes, ``MASK_CODE`` where masked; drop: [B] bool, caption removed from GATS.
        Returns image logits [B, N, 512]."""
        if image.shape[1] != self.image_tokens:
            raise ValueError(f"an image is {self.image_tokens} codes, got {image.shape[1]}")
        length = text.shape[1]
        steps = {
            TEXT: self.text_steps(length, text.device),
            IMAGE: torch.full((image.shape[1],), length, device=text.device),
        }
        hidden = self.model(
            {TEXT: text, IMAGE: image},
            steps=steps,
            mask={TEXT: text_mask},
            drop={TEXT: drop} if drop is not None else None,
            outputs=(IMAGE,),
        )
        return self.image_logits(hidden[IMAGE])

    @torch.inference_mode()
    def generate(
        self,
        text: Tensor,
        text_mask: Tensor,
        iterations: int = 8,
        guidance: float = 0.0,
        choice_temperature: float = 4.5,
        generator: torch.Generator | None = None,
        unconditional: bool = False,
        on_iteration: Callable[[Tensor], None] | None = None,
        temperature: float = 1.0,
    ) -> Tensor:
        """MaskGIT decoding of one image per caption: text, text_mask [B, L] -> codes [B, N].

        The caption runs through the LM once; each iteration evaluates the image step without
        committing it. ``guidance`` λ != 0 decodes from l_c + λ (l_c - l_u), the unconditional
        logits coming from a second half of the batch with the caption dropped from GATS.
        ``unconditional`` drops the caption everywhere (the chance baseline). ``on_iteration``
        (optional) is called with the codes after each iteration (``MASK_CODE`` where masked).
        ``temperature``: of the codes' sampling (:func:`gats_mm.core.maskgit.decode`).
        """
        b, length = text.shape
        guided = guidance != 0 and not unconditional
        rows = 2 * b if guided else b
        drop = torch.zeros(rows, dtype=torch.bool, device=text.device)
        drop[b:] = guided
        drop[:] |= unconditional
        repeat = 2 if guided else 1
        session = self.model.session(rows, drop={TEXT: drop}, outputs=(IMAGE,), copies=repeat)
        session.step(
            {TEXT: text.repeat(repeat, 1)},
            steps={TEXT: self.text_steps(length, text.device)},
            mask={TEXT: text_mask.repeat(repeat, 1)},
        )

        def predict(codes: Tensor) -> Tensor:
            hidden = session.step({IMAGE: codes.repeat(repeat, 1)}, step=length, commit=False)[IMAGE]
            logits = self.image_logits(hidden)
            if not guided:
                return logits
            conditional, unconditional_logits = logits.chunk(2)
            return guided_logits(conditional, unconditional_logits, guidance)

        return decode(
            predict,
            b,
            self.image_tokens,
            MASK_CODE,
            iterations=iterations,
            choice_temperature=choice_temperature,
            generator=generator,
            device=text.device,
            on_iteration=on_iteration,
            temperature=temperature,
        )

    # -- checkpoints ------------------------------------------------------------------------------

    def checkpoint_config(self, directory: Path) -> dict:
        """The vision model and its GATS (not the frozen LM: ours is referenced by path and SHA-256
        of its weights, relative to ``directory`` when it can be; MiniLM by name)."""
        if self.language == "lm" and self.lm_path is None:
            raise ValueError("save_pretrained needs the LM's folder (pass lm_path when building the ViT)")
        config = {
            "vision": self.vision.config,
            "gats": {**self.gats.config, "modalities": [asdict(m) for m in self.gats.modalities.values()]},
            "language": self.language,
        }
        if self.language == "lm":
            config["lm"] = reference(self.lm_path, directory)
        return config

    def trained(self) -> nn.Module:
        return _Trained(self)

    @classmethod
    def from_config(cls, config: dict, directory: Path, lm: str | Path | None = None) -> ViT:
        """Our LM from ``lm`` or the folder the config names, which must hold the same weights it
        was trained with (checked by hash); MiniLM from its wheel."""
        language = config.get("language", "lm")
        if language not in LANGUAGES:
            raise CheckpointError(f"{directory}: unknown language model {language!r} (expected one of {LANGUAGES})")
        if language == "minilm":
            if lm is not None:
                raise CheckpointError(f"{directory} reads text with MiniLM; it takes no language model folder")
            lm_path, text_model = None, minilm_component()
        else:
            if lm is not None:
                lm_path = Path(lm)
                if weights_sha256(lm_path) != config["lm"]["sha256"]:
                    raise CheckpointError(
                        f"{lm_path}: not the language model {directory} was trained with (hash differs)"
                    )
            else:
                lm_path = find_referenced(directory, config["lm"], DEFAULT_LM, "language model")
            text_model = Transformer.from_pretrained(lm_path)
        gats_config = dict(config["gats"])
        modalities = [Modality(**m) for m in gats_config.pop("modalities")]
        return cls(text_model, Transformer(**config["vision"]), GATS(modalities, **gats_config), lm_path, language)


class _Trained(nn.Module):
    """The trained parts of a ViT, as the checkpoint stores them: ``vision.*`` and ``gats.*``."""

    def __init__(self, vit: ViT):
        super().__init__()
        self.vision, self.gats = vit.vision, vit.gats
