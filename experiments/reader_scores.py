"""Does the reader choose better by the prompt's attribute words than by its whole likelihood? (docs/shapes.md)

    python experiments/reader_scores.py [--n 150] [--seed 1] [--candidates 8] [--cache runs/rerank]

Draws every prompt of both evaluation sets (``--n`` each, at ``--seed``, the selection seed)
``--candidates`` times with the shipped bimodal model at temperature 1 (the drawings are cached in
``--cache``, so a second run only scores), reads each drawing back with the scene detector, and
scores each candidate, from one teacher-forced pass of the prompt over its pixels encoded again,
four ways:

- ``likelihood``: log p(prompt | drawing), what ``gats_mm.inference.text_to_image.choose`` ships;
- ``posterior``: at each colour and shape word of the prompt, the log-probability of its value
  against the other values (a shape's synonyms pooled), summed: how sure the reader is of what the
  prompt says, whatever it thinks of the rest of the sentence;
- ``shape_posterior``: the same over shape words only; ``lik+post``: the sum of the first two.

Prints, per set, block count and k = 1, 2, 4, 8 (the first k candidates), how often the chosen
drawing is exact, and the oracle (any of the k exact); writes them as JSON in ``--cache``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from gats_mm.evaluate.t2i import prompts
from gats_mm.inference.text_to_image import generate_images
from gats_mm.models.bimodal import load_model
from gats_mm.models.text import encode, load_tokenizer
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_BIMODAL, DEFAULT_VQ
from gats_mm.world.description import COLORS
from gats_mm.world.detector import detect
from gats_mm.world.language import SHAPE_WORDS
from gats_mm.world.splits import EVALUATION_SETS


def word_posteriors(log_probs: torch.Tensor, targets: torch.Tensor, values: list[list[int]]) -> torch.Tensor:
    """[B]: summed over the positions whose next token is one of ``values``' ids, the log-probability
    of that token's value (its ids pooled) against all values'. log_probs [B, L, V] of the next
    token at each position, targets [B, L] the tokens that follow."""
    value_of = torch.full((log_probs.shape[-1],), -1, dtype=torch.long)
    for index, ids in enumerate(values):
        value_of[ids] = index
    pooled = torch.stack([log_probs[..., ids].logsumexp(-1) for ids in values], -1)  # [B, L, values]
    normalised = pooled - pooled.logsumexp(-1, keepdim=True)
    value = value_of[targets]
    return (normalised.gather(-1, value.clamp(min=0)[..., None])[..., 0] * (value >= 0)).sum(1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=150)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--candidates", type=int, default=8)
    parser.add_argument("--cache", type=Path, default=Path("runs/rerank"))
    args = parser.parse_args()
    model, vq = load_model(DEFAULT_BIMODAL).eval(), VQTokenizer.from_pretrained(DEFAULT_VQ).eval()
    tokenizer = load_tokenizer()

    def token(word: str) -> int:
        ids = encode(tokenizer, word, add_special=False)
        assert len(ids) == 1, (word, ids)  # every word of the grammar is one token
        return ids[0]

    shapes = [[token(w) for w in words] for words in SHAPE_WORDS.values()]
    colours = [[token(c)] for c in COLORS]
    k = args.candidates
    args.cache.mkdir(parents=True, exist_ok=True)
    result = {}
    for which in EVALUATION_SETS:
        cases = prompts(args.n, args.seed, which)
        texts = [text for _, text in cases]
        cached = args.cache / f"{which}_n{args.n}_s{args.seed}_k{k}.npz"
        if cached.exists():
            drawn = np.load(cached)["drawn"]
        else:
            drawn = generate_images(model, vq, [t for t in texts for _ in range(k)], seed=args.seed)
            drawn = drawn.reshape(len(texts), k, *drawn.shape[1:])
            np.savez(cached, drawn=drawn)
        exact = np.array([[detect(image).summary() == scene.summary() for image in row]
                          for (scene, _), row in zip(cases, drawn, strict=True)])  # fmt: skip
        flat = drawn.reshape(-1, *drawn.shape[2:])
        ids, mask = model.tokenize([t for t in texts for _ in range(k)])
        parts = {"likelihood": [], "shape": [], "colour": []}
        with torch.inference_mode():
            for start in range(0, len(flat), 100):
                codes = vq.encode(torch.from_numpy(flat[start : start + 100])).flatten(1)
                i, m = ids[start : start + 100], mask[start : start + 100]
                log_probs = model.caption_logits(codes, i, m).float().log_softmax(-1)[:, :-1]
                targets, real = i[:, 1:], (m[:, 1:] & m[:, :-1]).float()
                parts["likelihood"].append((log_probs.gather(-1, targets[..., None])[..., 0] * real).sum(1))
                parts["shape"].append(word_posteriors(log_probs, targets, shapes))
                parts["colour"].append(word_posteriors(log_probs, targets, colours))
        likelihood, shape, colour = (torch.cat(parts[name]) for name in ("likelihood", "shape", "colour"))
        scores = {
            "likelihood": likelihood,
            "posterior": shape + colour,
            "shape_posterior": shape,
            "lik+post": likelihood + shape + colour,
        }
        blocks = np.array([len(scene.blocks) for scene, _ in cases])
        rows = {}
        for name, score in scores.items():
            score = score.view(len(texts), k).numpy()
            for first in (1, 2, 4, 8):
                chosen = exact[np.arange(len(cases)), score[:, :first].argmax(1)]
                for size in (1, 2):
                    rows[f"{name} k{first} b{size}"] = float(chosen[blocks == size].mean())
        for size in (1, 2):
            for first in (1, 2, 4, 8):
                rows[f"oracle k{first} b{size}"] = float(exact[blocks == size, :first].any(1).mean())
        result[which] = rows
        print(which)
        for key, value in rows.items():
            print(f"  {key}: {value:.3f}")
    (args.cache / f"result_n{args.n}_s{args.seed}_k{k}.json").write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
