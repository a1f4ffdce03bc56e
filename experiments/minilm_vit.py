"""Experiment (docs/text_to_image.md): MiniLM, frozen and bidirectional, as the ViT's text encoder.

The shipped ViT never reads the caption's colour word (``colour_swap_gap`` 0.009 nats per block
code after 1600 steps). Does a text encoder whose every token carries the sentence change that?
Same vision model, GATS and MaskGIT loss as ``gats-mm train vit`` (batch 32, caption dropped with
p = 0.1, Adam lr 1e-3 after 100 warm-up steps, held constant), the caption fed to MiniLM as one
step and the image one step later. Every 100 steps the sensitivity of
:func:`gats_mm.evaluate.t2i.word_sensitivity` is measured on the same 100 held-out one-block test
renders and appended as a JSON line to the log.

    python experiments/minilm_vit.py --steps 3000 --log minilm-vit.jsonl --data data/train
"""

import argparse
import json
import time

import numpy as np
import torch

from gats_mm import Composite
from gats_mm.core.maskgit import mask_tokens, maskgit_loss
from gats_mm.evaluate.t2i import word_sensitivity
from gats_mm.models.hf import minilm, wrap
from gats_mm.models.vit import CODEBOOK, IMAGE, MASK_CODE, TEXT, vision_model, vit_gats
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_VQ
from gats_mm.train.text_image import image_codes
from gats_mm.world.language import caption


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--log", required=True, help="JSON lines of the sensitivity every 100 steps")
    parser.add_argument("--data", default="data/train", help="a `gats-mm data build` training folder")
    parser.add_argument("--vq", default=str(DEFAULT_VQ))
    args = parser.parse_args()

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    model, tok = minilm()
    vision = vision_model()
    gats = vit_gats(model.config.hidden_size, vision.width)
    joint = Composite({TEXT: wrap(model), IMAGE: vision}, gats, frozen=(TEXT,))
    codes, scenes = image_codes(args.data, args.vq, progress=False)
    vq = VQTokenizer.from_pretrained(args.vq).eval()

    def logits(text, mask, image, drop=None):
        steps = {TEXT: torch.zeros(text.shape[1], dtype=torch.long), IMAGE: torch.ones(image.shape[1]).long()}
        drop = {TEXT: drop} if drop is not None else None
        return joint({TEXT: text, IMAGE: image}, steps=steps, mask={TEXT: mask}, drop=drop)[IMAGE] @ (
            vision.tokens.weight[:CODEBOOK].T
        )

    def predict(texts, drop, image):
        joint.eval()
        text, mask = tok(texts)
        out = logits(text, mask, image, torch.full((len(texts),), drop))
        joint.train()
        return out

    def probe(step):
        record = {"step": step, **word_sensitivity(predict, vq, n=100, seed=0)}
        print(json.dumps(record), flush=True)
        with open(args.log, "a") as f:
            f.write(json.dumps(record) + "\n")

    trained = [p for p in joint.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(trained, lr=1e-3)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: min(1.0, (s + 1) / 100))
    start = time.time()
    probe(0)
    for step in range(1, args.steps + 1):
        index = rng.integers(len(codes), size=32)
        text, mask = tok([caption(scenes[i], rng) for i in index])
        targets = torch.from_numpy(codes[index]).long()
        inputs, masked = mask_tokens(targets, MASK_CODE)
        loss = maskgit_loss(logits(text, mask, inputs, torch.rand(32) < 0.1), targets, masked)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        if step % 20 == 0:
            print(f"step {step} loss {loss.item():.3f} {time.time() - start:.0f}s", flush=True)
        if step % 100 == 0:
            probe(step)


if __name__ == "__main__":
    main()
