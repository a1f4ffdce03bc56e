"""Recipe: pretrain the ViT through GATS against the frozen LM (``gats-mm train vit``, section 5.2).

One pass per batch: the caption (one step per token; all at one step when MiniLM reads it,
``language="minilm"``) then the image's VQ codes (one step), masked
at a cosine-schedule ratio; the MaskGIT loss is the cross-entropy on masked codes only. The vision
model and the GATS are trained from scratch; the LM is frozen. The caption is dropped from GATS
with probability ``caption_drop`` per sample, which trains the unconditional model that
classifier-free guidance needs (section 3.1). Batches, validation and the loop are
:mod:`gats_mm.train.text_image`'s. Validation scores the fixed masked images with the caption
(``val_loss``) and with it dropped (``val_loss_unconditional``; the gap is what the caption is
worth). ``block_weight`` > 1 weights the loss at the codes of blocks
(:func:`gats_mm.train.text_image.code_weights`), where the shape is: a block covers about 10 of
the 256 codes, the table the rest.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from gats_mm.core.checkpoint import read_config
from gats_mm.core.gats import GATS, Modality
from gats_mm.core.maskgit import masked_weight, maskgit_loss
from gats_mm.core.transformer import Transformer
from gats_mm.models.languages import minilm_component, tokenizer
from gats_mm.models.vit import TEXT, ViT, vision_model, vit_gats
from gats_mm.paths import DEFAULT_VQ
from gats_mm.train import distributed
from gats_mm.train.text_image import Batch, code_weights, fit, prepare, validation_loss


def train_vit(
    data: str | Path,
    val_data: str | Path,
    out: str | Path,
    lm: str | Path,
    vq: str | Path = DEFAULT_VQ,
    steps: int = 1600,
    seed: int = 0,
    batch_size: int = 32,
    lr: float = 1e-3,
    warmup: int = 100,
    caption_drop: float = 0.1,
    vision: dict | None = None,
    gats: dict | None = None,
    val_images: int = 256,
    log_every: int = 50,
    save_every: int = 250,
    log: str | Path = "runs/vit/log.jsonl",
    resume: bool = False,
    progress: bool = True,
    schedule: str = "cosine",
    language: str = "lm",
    init: str | Path | None = None,
    steer_text: bool = False,
    block_weight: float = 1.0,
) -> ViT:
    """Train the vision model and a GATS from scratch against the frozen LM at ``lm`` (or MiniLM,
    ``language="minilm"``, when ``lm`` is ignored); save the ViT in ``out``. ``vision``:
    :func:`vision_model` arguments; ``gats``: :func:`vit_gats` ones. ``steer_text``: the GATS
    writes into the caption stream too. ``init``: a ViT checkpoint to start the vision model and
    the GATS from instead of from scratch (its sizes and language model; with ``steer_text``
    the caption's new read-outs and gates start at GATS's identity). ``block_weight``: the MaskGIT
    loss's weight at the codes of blocks, against 1 at the table's."""
    if init is not None:
        if vision or gats:
            raise ValueError("--init takes the vision model's and the GATS's sizes from the checkpoint; give no sizes")
        language = read_config(init).get("language", "lm")
    (codes, scenes), val, rng = prepare(data, val_data, vq, val_images, seed, progress, tokenizer(language))
    if init is not None:
        start = ViT.from_pretrained(init, lm=lm if language == "lm" else None)
        vit = ViT(start.lm, start.vision, steering_text(start.gats, steer_text), start.lm_path, language)
    else:
        language_model = Transformer.from_pretrained(lm) if language == "lm" else minilm_component()
        vision_transformer = vision_model(**(vision or {}))
        vit = ViT(
            language_model,
            vision_transformer,
            vit_gats(
                language_model.width,
                vision_transformer.width,
                image_tokens=codes.shape[1],
                steer_text=steer_text,
                **(gats or {}),
            ),
            lm_path=lm if language == "lm" else None,
            language=language,
        )

    weight = code_weights(data, codes, block_weight, val[0].targets.device)

    def losses(b: Batch) -> dict[str, torch.Tensor]:
        logits = vit(b.text, b.text_mask, b.inputs, b.drop)
        total = maskgit_loss(logits, b.targets, b.masked, reduction="sum", weight=weight)
        return {"loss": distributed.share(total, masked_weight(b.targets, b.masked, weight))}

    def validate() -> dict[str, float]:
        return {
            "val_loss": validation_loss(vit, val, drop=False),
            "val_loss_unconditional": validation_loss(vit, val, drop=True),
        }

    return fit(
        vit, out, losses, validate, (codes, scenes), rng,
        steps=steps, batch_size=batch_size, lr=lr, warmup=warmup, caption_drop=caption_drop,
        log=log, log_every=log_every, save_every=save_every, progress=progress, resume=resume,
        schedule=schedule,
    )  # fmt: skip


def steering_text(gats: GATS, steer: bool) -> GATS:
    """A copy of ``gats`` (same sizes and weights) whose caption stream is steered when ``steer``
    (or when ``gats``'s already was); the read-outs and gates it adds start at identity."""
    modalities = [
        Modality(**{**asdict(m), "steered": m.steered or (steer and m.name == TEXT)}) for m in gats.modalities.values()
    ]
    copy = GATS(modalities, **gats.config)
    missing, unexpected = copy.load_state_dict(gats.state_dict(), strict=False)
    assert not unexpected and all(f".{TEXT}." in name for name in missing), (missing, unexpected)
    return copy


@dataclass(frozen=True)
class Stage:
    """One stage of a ViT schedule: ``steps`` optimiser steps from the previous stage's weights
    (the first from scratch) with a fresh Adam, peak ``lr`` after ``warmup`` steps, then
    ``schedule``; ``steer_text``: the GATS writes into the caption stream (from this stage on);
    ``seed``: the stage's batches and maskings."""

    steps: int
    lr: float
    warmup: int
    schedule: str
    steer_text: bool
    seed: int


# The shipped ViT's schedule (docs/text_to_image.md): image steering first, then the caption steered too.
SCHEDULE = (
    Stage(1600, 1e-3, 100, "cosine", False, 0),
    Stage(600, 5e-4, 50, "constant", True, 0),
    Stage(400, 5e-4, 50, "constant", True, 1),
    Stage(600, 5e-4, 50, "constant", True, 2),
    Stage(600, 5e-4, 50, "constant", True, 3),
)


def stage_paths(log: str | Path, k: int) -> tuple[Path, Path]:
    """(log, checkpoint folder) of stage ``k`` (1-based) of a schedule logged at ``log``:
    ``runs/vit/log.jsonl`` -> ``runs/vit/log.stage1.jsonl`` and ``runs/vit/log.stage1/``."""
    log = Path(log)
    return log.with_name(f"{log.stem}.stage{k}.jsonl"), log.with_name(f"{log.stem}.stage{k}")


def finished(log: Path, steps: int) -> bool:
    """Did the stage logged at ``log`` reach its last step (and save its model there)?"""
    try:
        lines = [line for line in log.read_text().splitlines() if line.strip()]
        return bool(lines) and json.loads(lines[-1])["step"] == steps
    except (FileNotFoundError, json.JSONDecodeError):
        return False


def train_vit_schedule(
    data: str | Path,
    val_data: str | Path,
    out: str | Path,
    lm: str | Path,
    vq: str | Path = DEFAULT_VQ,
    stages: tuple[Stage, ...] = SCHEDULE,
    log: str | Path = "runs/vit/log.jsonl",
    resume: bool = False,
    vision: dict | None = None,
    gats: dict | None = None,
    seed: int = 0,
    **options,
) -> ViT:
    """``stages`` (default the shipped :data:`SCHEDULE`) in one run, each through
    :func:`train_vit` from the one before; the last stage's model is saved in ``out``. Each stage
    logs to and saves its model beside ``log`` (:func:`stage_paths`). ``resume`` skips the stages
    that finished and resumes the first that did not from its newest saved state, so an
    interrupted schedule goes on from wherever it stopped. ``seed`` is added to every stage's
    own. ``options``: :func:`train_vit`'s others (batch size, caption drop, language, ...)."""
    if not stages:
        raise ValueError("a schedule needs at least one stage")
    previous = None
    for k, stage in enumerate(stages, 1):
        stage_log, stage_out = stage_paths(log, k)
        if k == len(stages):
            stage_out = Path(out)
        if resume and finished(stage_log, stage.steps) and (stage_out / "model.safetensors").is_file():
            previous = stage_out  # done before the interruption
            continue
        train_vit(
            data, val_data, stage_out, lm, vq, stage.steps, stage.seed + seed, lr=stage.lr, warmup=stage.warmup,
            schedule=stage.schedule, steer_text=stage.steer_text, log=stage_log, resume=resume, init=previous,
            vision=None if previous else vision, gats=None if previous else gats, **options,
        )  # fmt: skip
        previous = stage_out
    return ViT.from_pretrained(out, lm=lm if read_config(out).get("language", "lm") == "lm" else None)
