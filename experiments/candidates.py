"""How much does choosing among candidate drawings help, and how many to draw? (docs/shapes.md)

    python experiments/candidates.py [--checkpoint checkpoints/tiny/bimodal] [--reader DIR] \
        [--n 150] [--seed 1] [--candidates 8] [--guidance 1] [--temperature 1] [--json out.json]

Draws every prompt of both evaluation sets (``--n`` each, one and two blocks, at ``--seed``, the
selection seed) ``--candidates`` times with the model at ``--checkpoint``, scores each drawing
by how likely the bimodal model at ``--reader`` (default: the checkpoint itself) finds the
prompt as its caption (``gats_mm.inference.text_to_image.choose``), and reads every drawing
back with the scene detector. Then, for k = 1, 2, 4, ... up to ``--candidates`` (the first k
candidates of each prompt), prints how often the chosen drawing is exact (colour, shape and
cell, nothing extra), against the mean over single drawings and the oracle (any of the k exact:
what a perfect reader could choose).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from gats_mm.evaluate.t2i import prompts
from gats_mm.inference.text_to_image import choose, generate_images
from gats_mm.models.bimodal import load_model
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_BIMODAL, DEFAULT_VQ
from gats_mm.world.detector import detect
from gats_mm.world.splits import EVALUATION_SETS


def shown(value: object) -> str:
    """A setting as text, a path inside the working folder relative to it (the shipped defaults
    are absolute), so that a result file names no folder of the machine it was made on."""
    if isinstance(value, Path) and value.is_absolute() and value.is_relative_to(Path.cwd()):
        return str(value.relative_to(Path.cwd()))
    return str(value)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_BIMODAL)
    parser.add_argument("--reader", type=Path, default=None, help="the bimodal model that chooses (default: the model)")
    parser.add_argument("--n", type=int, default=150)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--candidates", type=int, default=8)
    parser.add_argument("--guidance", type=float, default=1.0)
    parser.add_argument("--temperature", type=float, default=1.0, help="the codes' sampling temperature")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    model, vq = load_model(args.checkpoint).eval(), VQTokenizer.from_pretrained(DEFAULT_VQ).eval()
    reader = model if args.reader is None else load_model(args.reader).eval()
    k, result = args.candidates, {"settings": {key: shown(value) for key, value in vars(args).items()}}
    for which in EVALUATION_SETS:
        cases = prompts(args.n, args.seed, which)
        texts = [text for _, text in cases]
        start = time.perf_counter()
        drawn = generate_images(
            model,
            vq,
            [t for t in texts for _ in range(k)],
            guidance=args.guidance,
            seed=args.seed,
            temperature=args.temperature,
        )
        drawn = drawn.reshape(len(texts), k, *drawn.shape[1:])
        seconds = time.perf_counter() - start
        scores = choose(reader, vq, texts, drawn)[1].numpy()
        exact = np.array([[detect(image).summary() == scene.summary() for image in row]
                          for (scene, _), row in zip(cases, drawn, strict=True)])  # fmt: skip
        blocks = np.array([len(scene.blocks) for scene, _ in cases])
        rows = []
        for first in sorted({min(2**i, k) for i in range(k.bit_length() + 1)}):
            chosen = exact[np.arange(len(cases)), scores[:, :first].argmax(1)]
            for size in (1, 2):
                sel = blocks == size
                rows.append({"candidates": first, "blocks": size, "prompts": int(sel.sum()),
                             "chosen_exact": float(chosen[sel].mean()),
                             "single_exact": float(exact[sel, :first].mean()),
                             "oracle_exact": float(exact[sel, :first].any(1).mean())})  # fmt: skip
        result[which] = {"rows": rows, "drawing_seconds_per_image": seconds / exact.size}
        print(f"\n{which}: {seconds / exact.size:.3f} s per drawing")
        print("| candidates | blocks | prompts | chosen exact | one drawing exact | oracle |")
        print("| ---: | ---: | ---: | ---: | ---: | ---: |")
        for r in rows:
            print(f"| {r['candidates']} | {r['blocks']} | {r['prompts']} | {100 * r['chosen_exact']:.1f}% "
                  f"| {100 * r['single_exact']:.1f}% | {100 * r['oracle_exact']:.1f}% |")  # fmt: skip
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
