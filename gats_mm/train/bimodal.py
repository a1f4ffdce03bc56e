"""Recipe: the bimodal model, after the GATS swap (``gats-mm train bimodal``, sections 5.1, 5.3).

The pretrained ViT's LM and vision model are kept, both frozen; its GATS is discarded and a new,
larger one (:func:`gats_mm.models.bimodal.bimodal_gats`) is trained from scratch. Each batch runs twice
through the same GATS: (a) caption then masked image, MaskGIT loss (caption dropped with
probability ``caption_drop``, for guidance); (b) the unmasked image then the caption, next-token
loss on the caption. loss = ``maskgit_weight`` * (a) + ``caption_weight`` * (b); a pass weighted 0 is skipped.
``block_weight`` > 1 weights (a) at the codes of blocks (:func:`gats_mm.train.text_image.block_codes`):
a block, where the shape is, covers about 10 of the 256 codes, the table the rest.

Validation: the same fixed masked images as the ViT run (so ``val_loss`` is on one scale with the
ViT's, the swap comparison of Figure 9), and ``val_caption_loss``, the next-token loss of their
captions given the image.
"""

from __future__ import annotations

from pathlib import Path

import torch

from gats_mm.core.checkpoint import read_config
from gats_mm.core.maskgit import masked_weight, maskgit_loss
from gats_mm.core.transformer import Transformer
from gats_mm.models.bimodal import Bimodal, swap
from gats_mm.models.language_model import next_token_loss, token_pairs
from gats_mm.models.languages import tokenizer
from gats_mm.models.vit import ViT
from gats_mm.paths import DEFAULT_VIT, DEFAULT_VQ
from gats_mm.train import distributed
from gats_mm.train.text_image import Batch, code_weights, fit, prepare, validation_loss


@torch.no_grad()
def caption_validation_loss(model: Bimodal, batches: list[Batch]) -> float:
    """Mean next-token loss per caption token pair over the validation batches, image given."""
    model.eval()
    total = count = 0.0
    for b in batches:
        pairs = int(token_pairs(b.text_mask).sum())
        total += (
            next_token_loss(model.caption_logits(b.targets, b.text, b.text_mask), b.text, b.text_mask).item() * pairs
        )
        count += pairs
    model.train()
    return total / count


def train_bimodal(
    data: str | Path,
    val_data: str | Path,
    out: str | Path,
    vision: str | Path | None = None,
    lm: str | Path | None = None,
    vq: str | Path = DEFAULT_VQ,
    steps: int = 400,
    seed: int = 0,
    batch_size: int = 32,
    lr: float = 1e-3,
    warmup: int = 50,
    caption_drop: float = 0.1,
    maskgit_weight: float = 1.0,
    caption_weight: float = 1.0,
    block_weight: float = 1.0,
    gats: dict | None = None,
    val_images: int = 256,
    log_every: int = 25,
    save_every: int = 100,
    log: str | Path = "runs/bimodal/log.jsonl",
    resume: bool = False,
    progress: bool = True,
    schedule: str = "cosine",
    init: str | Path | None = None,
) -> Bimodal:
    """Swap the GATS of the ViT at ``vision`` (default the shipped ViT; its LM from ``lm``,
    default the one it names; a ViT that read with MiniLM keeps only its vision model and needs
    ``lm``) for a new one (``gats``: :func:`bimodal_gats` arguments), train it in two passes per
    batch, and save the bimodal model in ``out``. ``init``: a bimodal checkpoint to go on
    training instead (its LM, vision model and GATS, sizes and weights; a new optimiser and
    schedule)."""
    if maskgit_weight < 0 or caption_weight < 0 or maskgit_weight + caption_weight == 0:
        raise ValueError("the loss weights must be >= 0 and not both 0")
    if init is not None and (vision is not None or lm is not None or gats):
        raise ValueError("--init takes the LM, the vision model and the GATS from its checkpoint; give none of them")
    train_data, val, rng = prepare(data, val_data, vq, val_images, seed, progress, tokenizer("lm"))
    vision = DEFAULT_VIT if vision is None else vision
    if init is not None:
        model = Bimodal.from_pretrained(init).train()
    elif read_config(vision).get("language", "lm") == "lm":
        model = swap(ViT.from_pretrained(vision, lm=lm), **(gats or {}))
    elif lm is None:
        raise ValueError(f"{vision} read its captions with MiniLM, which cannot caption; name our LM with --lm")
    else:
        model = swap(ViT.from_pretrained(vision), Transformer.from_pretrained(lm), lm, **(gats or {}))
    weight = code_weights(data, train_data[0], block_weight, val[0].targets.device)

    def losses(b: Batch) -> dict[str, torch.Tensor]:
        parts = {}
        if maskgit_weight:  # a pass weighted 0 is not run (an ablation costs only the other pass)
            logits = model(b.text, b.text_mask, b.inputs, b.drop)
            image = maskgit_loss(logits, b.targets, b.masked, reduction="sum", weight=weight)
            parts["maskgit_loss"] = distributed.share(image, masked_weight(b.targets, b.masked, weight))
        if caption_weight:
            text = next_token_loss(
                model.caption_logits(b.targets, b.text, b.text_mask), b.text, b.text_mask, reduction="sum"
            )
            parts["caption_loss"] = distributed.share(text, token_pairs(b.text_mask).sum())
        loss = maskgit_weight * parts.get("maskgit_loss", 0) + caption_weight * parts.get("caption_loss", 0)
        return {"loss": loss, **parts}

    def validate() -> dict[str, float]:
        return {
            "val_loss": validation_loss(model, val, drop=False),
            "val_loss_unconditional": validation_loss(model, val, drop=True),
            "val_caption_loss": caption_validation_loss(model, val),
        }

    return fit(
        model, out, losses, validate, train_data, rng,
        steps=steps, batch_size=batch_size, lr=lr, warmup=warmup, caption_drop=caption_drop,
        log=log, log_every=log_every, save_every=save_every, progress=progress, resume=resume,
        schedule=schedule,
    )  # fmt: skip
