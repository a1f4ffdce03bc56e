"""Experiment (docs/text_to_image.md): let the ViT's GATS steer the caption stream too.

The shipped ViT reads the caption's place words but not its colour word: our causal LM keeps the
colour at the colour token alone, and the image queries never learn to find that one token among
~276. MiniLM, whose every token carries the sentence, gets the colour read but not the place
(its last layers hardly tell "top left" from "bottom right"). Here GATS also writes into the
caption (``vit_gats(steer_text=True)``): caption tokens gather the caption tokens before them (a
softmax over ~20, not ~276) and can copy the colour into the tokens after it, where a diffuse
image query picks it up. Starts from a ViT (``--init``: the first-stage ViT of
docs/text_to_image.md; its vision model and GATS, the new text read-outs and gates at GATS's
identity) and fine-tunes both at a constant learning rate
after warm-up, the rest as ``gats-mm train vit``; logs the validation loss, ``placement`` and
the word sensitivity every ``--log-every`` steps.

    python experiments/steer_text_vit.py --init checkpoints/tiny/vit --steps 600 --out data/vit-steer-text

(the shipped ``checkpoints/tiny/vit`` is this run's output; the first stage is that folder at
commit 2df13e0.) ``gats-mm train vit --init ... --steer-text`` trains the same recipe.
"""

import argparse
from pathlib import Path

import torch

from gats_mm.core.maskgit import maskgit_loss
from gats_mm.evaluate.t2i import placement, sensitivity
from gats_mm.models.languages import tokenizer
from gats_mm.models.vit import ViT
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_VQ
from gats_mm.train.text_image import Batch, fit, prepare, validation_loss
from gats_mm.train.vit import steering_text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for the model and its log")
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--lr", type=float, default=5e-4)
    parser.add_argument("--log-every", type=int, default=100)
    parser.add_argument("--data", default="data/train")
    parser.add_argument("--val-data", default="data/val")
    parser.add_argument("--init", type=Path, required=True, help="the ViT to continue (the first stage)")
    args = parser.parse_args()

    data, val, rng = prepare(args.data, args.val_data, DEFAULT_VQ, 256, 0, True, tokenizer("lm"))
    start = ViT.from_pretrained(args.init)
    vit = ViT(start.lm, start.vision, steering_text(start.gats, True), lm_path=start.lm_path)
    vq = VQTokenizer.from_pretrained().eval()

    def losses(b: Batch) -> dict[str, torch.Tensor]:
        return {"loss": maskgit_loss(vit(b.text, b.text_mask, b.inputs, b.drop), b.targets, b.masked)}

    def validate() -> dict[str, float]:
        vit.eval()
        with torch.no_grad():
            probes = placement(vit) | sensitivity(vit, vq, 100, 0)
        return {"val_loss": validation_loss(vit, val, drop=False)} | probes

    fit(
        vit, args.out / "model", losses, validate, data, rng, steps=args.steps, batch_size=32, lr=args.lr,
        warmup=50, caption_drop=0.1, log=args.out / "log.jsonl", log_every=args.log_every, save_every=100,
        progress=True, schedule="constant",
    )  # fmt: skip


if __name__ == "__main__":
    main()
