"""Which side keeps the ViT from drawing shape: upper bounds at one budget (section 5.2).

The shipped ViT draws the prompted colour in the prompted cell but not the prompted shape. Each
variant continues it for the same ``--steps`` with the recipe of its last stages (caption
steered, Adam at a constant rate after a short warm-up), changing one side:

- ``baseline``: nothing changed (a sixth stage of the shipped recipe);
- ``text``: the language model trained jointly instead of frozen, so the caption's states carry
  whatever the image loss asks of them: an upper bound on what a better LM could give;
- ``image``: the MaskGIT loss weighted ``--block-weight`` times at masked codes of a block
  (codes that mostly show block pixels in training renders; a block covers about 10 of 256);
- ``both``: the two together;
- ``infill``: in ``--infill-share`` of each batch, the masking is instead a square of codes
  around one block (the bounding square of its connected block codes, one code wider: the
  outline tells nothing of the shape) with the rest of the image given, the situation of the
  last MaskGIT iterations, which :mod:`experiments.infill_probe` scores.

``--upright`` trains (any variant) on copies of ``--data`` and ``--val-data`` whose blocks all
stand at yaw 0, the same scenes otherwise, written under ``--out``: the image without the
continuum of rotations (the evaluations still draw and read any yaw the detector meets).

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
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from gats_mm.evaluate.t2i import evaluate_t2i, sensitivity
from gats_mm.models.vit import CODEBOOK, MASK_CODE, ViT
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_VIT, DEFAULT_VQ
from gats_mm.train import distributed
from gats_mm.train.text_image import Batch, block_codes, fit, prepare, validation_loss
from gats_mm.world.dataset import MANIFEST, save_array_atomic, write_atomic
from gats_mm.world.dataset import load as load_world
from gats_mm.world.description import Scene
from gats_mm.world.scene import render

VARIANTS = ("baseline", "text", "image", "both", "infill")


class JointViT(ViT):
    """A ViT whose language model trains with it (nothing frozen)."""

    frozen = ()


def block_squares(targets: torch.Tensor, blocks: torch.Tensor, rows: torch.Tensor, generator: torch.Generator):
    """[B, N] bool: for each sample in ``rows``, the bounding square (one code wider) of the
    8-connected block codes (``blocks`` [CODEBOOK] bool) around one of its block codes drawn by
    ``generator``; nothing for the other samples or one without a block code."""
    side = int(targets.shape[1] ** 0.5)
    on = blocks[targets].view(-1, side, side).numpy()
    squares = np.zeros(on.shape, bool)
    for row in rows.tolist():
        cells = np.argwhere(on[row])
        if not len(cells):
            continue
        seen, todo = set(), [tuple(cells[int(torch.randint(len(cells), (1,), generator=generator))])]
        while todo:
            r, c = todo.pop()
            if (r, c) in seen or not (0 <= r < side and 0 <= c < side and on[row, r, c]):
                continue
            seen.add((r, c))
            todo += [(r + dr, c + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)]
        rs, cs = zip(*seen, strict=True)
        squares[row, max(min(rs) - 1, 0) : max(rs) + 2, max(min(cs) - 1, 0) : max(cs) + 2] = True
    return torch.from_numpy(squares.reshape(len(on), -1))


def upright_copy(source: Path, out: Path) -> Path:
    """A copy of dataset folder ``source`` in ``out``, every block turned to yaw 0 and re-rendered."""
    request = json.loads((source / MANIFEST).read_text())
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / MANIFEST, json.dumps(request, indent=2).encode())
    scenes = [Scene(tuple(replace(b, yaw=0.0) for b in s.blocks)) for s in load_world(source)[1]]
    size, shard = request["size"], request["shard_size"]
    for k, start in enumerate(range(0, len(scenes), shard)):
        part = scenes[start : start + shard]
        write_atomic(out / f"scenes-{k:05d}.json", json.dumps([s.to_json() for s in part]).encode())
        save_array_atomic(out / f"images-{k:05d}.npy", np.stack([render(s, size) for s in part]))
    return out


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
    parser.add_argument(
        "--infill-share", type=float, default=0.5, help="infill: share of a batch masked as a block's square"
    )
    parser.add_argument("--upright", action="store_true", help="train on copies of the data with every block at yaw 0")
    parser.add_argument("--every", type=int, default=100, help="steps between validations")
    parser.add_argument("--seed", type=int, default=1, help="training seed and the sensitivity scenes' seed")
    parser.add_argument("--eval-n", type=int, default=200)
    parser.add_argument("--eval-seed", type=int, default=1, help="the selection seed (reports use another)")
    parser.add_argument("--out", type=Path, required=True, help="run folder (log and the ViT's trained parts)")
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()

    if args.upright:
        args.data = upright_copy(args.data, args.out / "data-train")
        args.val_data = upright_copy(args.val_data, args.out / "data-val")
    start = ViT.from_pretrained(args.init)
    joint = args.variant in ("text", "both")
    vit = (JointViT if joint else ViT)(start.lm, start.vision, start.gats, start.lm_path, start.language)
    if joint:
        vit.lm.requires_grad_(True)
    (codes, scenes), val, rng = prepare(args.data, args.val_data, args.vq, 256, args.seed, True, vit.tokenize)
    weight = torch.ones(CODEBOOK)
    blocks = block_codes(args.data, codes)
    if args.variant in ("image", "both"):
        weight[blocks] = args.block_weight
        print(f"{int(blocks.sum())} of {CODEBOOK} codes are block codes, weighted {args.block_weight}")
    vq = VQTokenizer.from_pretrained(args.vq)
    squares = torch.Generator().manual_seed(args.seed)

    def losses(b: Batch) -> dict[str, torch.Tensor]:
        if args.variant == "infill":
            rows = torch.nonzero(torch.rand(len(b.targets), generator=squares) < args.infill_share)[:, 0]
            square = block_squares(b.targets, blocks, rows, squares)
            chosen = square.any(1, keepdim=True)
            masked = torch.where(chosen, square, b.masked)
            b = b._replace(inputs=b.targets.masked_fill(masked, MASK_CODE), masked=masked)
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
