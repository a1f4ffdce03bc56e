"""Which side keeps the ViT from drawing shape: upper bounds at one budget (section 5.2).

The shipped ViT draws the prompted colour in the prompted cell but not the prompted shape. Each
variant continues it for the same ``--steps`` with the recipe of its last stages (caption
steered, Adam at a constant rate after a short warm-up), changing one side:

- ``baseline``: nothing changed (a sixth stage of the shipped recipe);
- ``text``: the language model trained jointly instead of frozen, so the caption's states carry
  whatever the image loss asks of them: an upper bound on what a better LM could give;
- ``image``: the MaskGIT loss weighted ``--block-weight`` times at masked codes of a block
  (codes that mostly show block pixels in training renders; a block covers about 10 of 256);
- ``both``: the two together.

Every ``--every`` steps it logs the validation loss and ``word_sensitivity`` (how many nats per
block code a wrong shape or colour word costs the fully masked prediction, on 100 test-split
one-block scenes of ``--seed``); at the end it runs ``evaluate_t2i`` on ``--eval-n`` prompts of
``--eval-seed`` and writes everything to ``--json``.

    python experiments/shape_bounds.py --variant text --data data/train --val-data data/val \\
        --steps 600 --out runs/shape_bounds/text --json docs/results/shape_bounds_text.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from gats_mm.data import load
from gats_mm.evaluate.t2i import block_patches, evaluate_t2i, sensitivity
from gats_mm.paths import DEFAULT_VIT, DEFAULT_VQ
from gats_mm.train import distributed
from gats_mm.train.text_image import Batch, fit, image_codes, prepare, validation_loss
from gats_mm.vit import CODEBOOK, ViT
from gats_mm.vq import VQTokenizer

VARIANTS = ("baseline", "text", "image", "both")


class JointViT(ViT):
    """A ViT whose language model trains with it (nothing frozen)."""

    frozen = ()


def block_codes(data: Path, vq: Path, n: int = 4000) -> torch.Tensor:
    """[CODEBOOK] bool: codes that show block pixels in most of the patches they encode, over
    the first ``n`` training renders (:func:`gats_mm.evaluate.t2i.block_patches`)."""
    images, _ = load(data)
    codes, _ = image_codes(data, vq)
    images, codes = images[:n], codes[:n].astype(np.int64)
    on_block = block_patches(images, int(codes.shape[1] ** 0.5))
    shown = np.bincount(codes.ravel(), weights=on_block.ravel(), minlength=CODEBOOK)
    used = np.bincount(codes.ravel(), minlength=CODEBOOK)
    return torch.from_numpy(shown > used / 2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", choices=VARIANTS, required=True)
    parser.add_argument("--data", type=Path, required=True, help="training dataset folder (gats-mm data build)")
    parser.add_argument("--val-data", type=Path, required=True, help="a --split val build")
    parser.add_argument("--init", type=Path, default=DEFAULT_VIT, help="the ViT continued (default: the shipped one)")
    parser.add_argument("--vq", type=Path, default=DEFAULT_VQ)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--lr", type=float, default=5e-4)
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--block-weight", type=float, default=5.0, help="loss weight of block codes (image, both)")
    parser.add_argument("--every", type=int, default=100, help="steps between validations")
    parser.add_argument("--seed", type=int, default=1, help="training seed and the sensitivity scenes' seed")
    parser.add_argument("--eval-n", type=int, default=200)
    parser.add_argument("--eval-seed", type=int, default=1, help="the selection seed (reports use another)")
    parser.add_argument("--out", type=Path, required=True, help="run folder (log and the ViT's trained parts)")
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()

    start = ViT.from_pretrained(args.init)
    joint = args.variant in ("text", "both")
    vit = (JointViT if joint else ViT)(start.lm, start.vision, start.gats, start.lm_path, start.language)
    if joint:
        vit.lm.requires_grad_(True)
    (codes, scenes), val, rng = prepare(args.data, args.val_data, args.vq, 256, args.seed, True, vit.tokenize)
    weight = torch.ones(CODEBOOK)
    if args.variant in ("image", "both"):
        blocks = block_codes(args.data, args.vq)
        weight[blocks] = args.block_weight
        print(f"{int(blocks.sum())} of {CODEBOOK} codes are block codes, weighted {args.block_weight}")
    vq = VQTokenizer.from_pretrained(args.vq)

    def losses(b: Batch) -> dict[str, torch.Tensor]:
        logits = vit(b.text, b.text_mask, b.inputs, b.drop)
        nll = F.cross_entropy(logits.transpose(1, 2), b.targets, reduction="none")
        w = weight.to(nll.device)[b.targets] * b.masked
        return {"loss": distributed.share((nll * w).sum(), w.sum())}

    def validate() -> dict[str, float]:
        figures = {
            "val_loss": validation_loss(vit, val, drop=False),
            "val_loss_unconditional": validation_loss(vit, val, drop=True),
        }
        vit.eval()
        figures |= sensitivity(vit, vq, 100, args.seed)
        vit.train()
        return figures

    args.out.mkdir(parents=True, exist_ok=True)
    log = args.out / "log.jsonl"
    fit(
        vit, args.out / "model", losses, validate, (codes, scenes), rng,
        steps=args.steps, batch_size=32, lr=args.lr, warmup=args.warmup, caption_drop=0.1,
        log=log, log_every=args.every, save_every=args.steps, progress=True, schedule="constant",
    )  # fmt: skip
    if joint:  # the LM the run trained: a ViT checkpoint names its LM by path and hash
        vit.lm.save_pretrained(args.out / "lm")
    curve = [json.loads(line) for line in log.read_text().splitlines()]
    curve = [{k: v for k, v in row.items() if k == "step" or "gap" in k or "val" in k} for row in curve]
    results = evaluate_t2i(vit.eval(), vq, args.eval_n, args.eval_seed, progress=True)
    settings = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
    record = {"settings": settings, "curve": [row for row in curve if "val_loss" in row], "t2i": results}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(record, indent=2) + "\n")
    keys = ("one_block_exact", "one_block_color_cell", "shape_accuracy", "shape_swap_gap")
    print(json.dumps({which: {k: results[which][k] for k in keys} for which in ("test", "compositional")}))


if __name__ == "__main__":
    main()
