"""Recipe: pretrain the language model on the world's text alone (``gats-mm train lm``).

The paper's language models are pretrained on text and then frozen (sections 3.2, 5.2); ours is
a causal :class:`Transformer` trained with next-token loss on the grammar's corpus: captions and
instructions of the ``text`` split's scenes, which hold every colour x shape combination (no
image is ever made of them), each block's shape and colour traits said with probability
``traits`` (:func:`gats_mm.world.language.corpus`). Held-out perplexity is measured on plain
grammar texts of the ``val`` split (other scenes and wordings) and of the ``test`` split (which
also names the held-out colour x shape combinations); :func:`gats_mm.evaluate.lm.attribute_probes`
says how the trained states carry a caption's shape and colour. With ``data`` (a folder from
``gats-mm data import``) the corpus is its training captions instead, and perplexity is measured
on its held-out captions.
One JSON line per step goes to ``log`` (the validation perplexity every ``log_every`` steps).
Under torchrun each rank trains on its rows of the global batch (:mod:`gats_mm.train.distributed`).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch

from gats_mm.core.transformer import Transformer
from gats_mm.data import describe, is_import, load
from gats_mm.models.language_model import next_token_loss, perplexity, tied_logits, token_pairs
from gats_mm.models.text import load_tokenizer, tokenize
from gats_mm.train import distributed
from gats_mm.train.optim import optimizer_step, warmup_schedule
from gats_mm.train.run import Run
from gats_mm.world.language import corpus

DEFAULT_TRAITS = 0.5  # how often a corpus caption says a block's shape trait, and its colour trait (docs/shapes.md)


def train_lm(
    out: str | Path,
    steps: int = 2000,
    seed: int = 0,
    texts: int = 50_000,
    batch_size: int = 64,
    lr: float = 1e-3,
    width: int = 128,
    depth: int = 4,
    heads: int = 4,
    mlp_width: int | None = None,
    held_out: int = 2000,
    log_every: int = 100,
    save_every: int = 250,
    log: str | Path = "runs/lm/log.jsonl",
    resume: bool = False,
    progress: bool = True,
    data: str | Path | None = None,
    traits: float = DEFAULT_TRAITS,
) -> tuple[Transformer, dict]:
    """Train, save the model in ``out`` and return it with its held-out figures; ``resume``
    continues the run logged at ``log`` from its last saved state (:class:`Run`)."""
    if steps < 1 or batch_size < 1 or texts < 1:
        raise ValueError("--steps, --batch-size and --texts must be >= 1")
    device = distributed.init()
    rows = distributed.rows(batch_size)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if data is None:
        if not 0 <= traits <= 1:
            raise ValueError(f"--traits must lie in [0, 1], got {traits}")
        train_texts = corpus(texts, seed, split="text", traits=traits)
        held = {s: corpus(held_out, seed, split=s) for s in ("val", "test")}
    elif not is_import(data):  # a world build is one split: its "held-out" texts would be its own
        raise ValueError(f"{data}: --data takes a folder from `gats-mm data import`; the world's text is its grammar")
    else:
        train_texts = [describe(d, rng) for d in load(data, "train")[1]]
        held = {"val": [describe(d, rng) for d in load(data, "heldout")[1]]}
    ids, mask = tokenize(train_texts)
    held = {s: tuple(t.to(device) for t in tokenize(held_texts)) for s, held_texts in held.items()}
    val = held["val"]
    vocab = load_tokenizer().get_vocab_size()
    model = Transformer(vocab_size=vocab, width=width, depth=depth, heads=heads, mlp_width=mlp_width).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    schedule = warmup_schedule(optimizer, 100, steps)
    save = functools.partial(model.save_pretrained, out)
    run = Run(steps, model, optimizer, schedule, rng, log, save, resume, save_every, progress=progress)

    def validate() -> dict[str, float]:
        return {"val_perplexity": perplexity(model, *val)}

    def losses(x: torch.Tensor, m: torch.Tensor) -> dict[str, torch.Tensor]:
        total = next_token_loss(tied_logits(model, model(x, mask=m)), x, m, reduction="sum")
        return {"loss": distributed.share(total, token_pairs(m).sum())}

    objective = distributed.wrap(model, losses)
    for step in run:
        batch = torch.from_numpy(rng.integers(len(ids), size=batch_size)[rows])
        loss = objective(ids[batch].to(device), mask[batch].to(device))["loss"]
        norm = optimizer_step(loss, optimizer, schedule, step)
        validation = validate if step % log_every == 0 or step == steps else None
        run.record(step, {"loss": loss.item()}, norm, batch_size, validation)
        run.end_of(step)
    model.eval()
    results = {f"{s}_perplexity": perplexity(model, *t) for s, t in held.items()}
    if data is None:  # the probes ask about the world's captions
        from gats_mm.evaluate.lm import attribute_probes

        results["probes"] = attribute_probes(model, seed=seed)
    results |= {"steps": steps, "seed": seed, "texts": len(train_texts), "held_out_texts": len(val[0])}
    return model, results
