"""Caption decoding speed: our KV-cached Session, the same decoder re-run without a cache, and
HuggingFace transformers' ``GPT2LMHeadModel.generate`` (section 5.1).

Ours is a :class:`gats_mm.models.bimodal.Bimodal` with the shipped bimodal model's shapes (its LM, vision
model and GATS: depth, width, heads, MLP width), all randomly initialised: cost does not depend on
the weights. Per image it feeds the 256 VQ codes as one step, then [BOS] + "An image
of", then decodes greedily, running the GATS layers at every token. The reference is GPT-2 with
the LM's width, depth, heads, MLP width and vocabulary, randomly initialised, ``use_cache=True``,
greedy, given the same prompt tokens (and no image). Both decode exactly ``--tokens`` new tokens:
the LM's tied ``[EOS]`` embedding row is zeroed, so greedy decoding never picks [EOS] (its logit is
0, below the largest of the other random logits), and GPT-2 runs with ``min_new_tokens`` =
``max_new_tokens``. Tokens/s counts new tokens over the whole call (prefill included), median of
the repeats, the decoders timed in turns. Needs the ``bench`` extra: ``pip install -e ".[bench]"``.
"""

from __future__ import annotations

import argparse
import functools
import statistics
from pathlib import Path

import torch
from timing import time_ms
from transformers import GPT2Config, GPT2LMHeadModel

from gats_mm.core.checkpoint import read_config
from gats_mm.core.transformer import Transformer
from gats_mm.inference.captioning import PROMPT, prompt_ids
from gats_mm.models.bimodal import swap
from gats_mm.models.text import BOS_ID, EOS_ID
from gats_mm.models.vit import CODEBOOK, ViT, vit_gats

ROOT = Path(__file__).resolve().parents[1]


def ours(lm_config: dict, vision_config: dict, gats_config: dict, device: str):
    """A randomly initialised bimodal model of the shipped shapes that never decodes [EOS]."""
    lm, vision = Transformer(**lm_config), Transformer(**vision_config)
    with torch.no_grad():
        lm.tokens.weight[EOS_ID] = 0
    vit = ViT(lm, vision, vit_gats(lm.width, vision.width))
    shape = {k: gats_config[k] for k in ("depth", "width", "heads", "mlp_width")}
    return swap(vit, **shape).to(device).eval()


def gpt2(lm_config: dict, device: str) -> GPT2LMHeadModel:
    config = GPT2Config(
        vocab_size=lm_config["vocab_size"],
        n_embd=lm_config["width"],
        n_layer=lm_config["depth"],
        n_head=lm_config["heads"],
        n_inner=lm_config["mlp_width"],
        bos_token_id=BOS_ID,
        eos_token_id=EOS_ID,
    )
    return GPT2LMHeadModel(config).to(device).eval()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--tokens", type=int, default=32, help="new tokens per caption")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.manual_seed(0)
    dev, n = args.device, args.tokens
    lm_config = {k: v for k, v in read_config(ROOT / "checkpoints" / "tiny" / "lm").items() if k != "kind"}
    shipped = read_config(ROOT / "checkpoints" / "tiny" / "bimodal")
    vision_config, gats_config = shipped["vision"], shipped["gats"]
    model, reference = ours(lm_config, vision_config, gats_config, dev), gpt2(lm_config, dev)
    prompt = prompt_ids(PROMPT)

    rows = []
    for batch in (1, 8):
        image = torch.randint(CODEBOOK, (batch, model.image_tokens), device=dev)
        ids = torch.tensor(prompt, device=dev).repeat(batch, 1)
        calls = {
            "cache": functools.partial(model.caption, image, prompt, max_tokens=n),
            "no cache": functools.partial(model.caption, image, prompt, max_tokens=n, cache=False),
            "gpt2": functools.partial(
                torch.inference_mode()(reference.generate),
                input_ids=ids,
                attention_mask=torch.ones_like(ids),
                max_new_tokens=n,
                min_new_tokens=n,
                do_sample=False,
                use_cache=True,
                pad_token_id=0,
            ),
        }
        lengths = {len(c.ids) for c in calls["cache"]()} | {calls["gpt2"]().shape[1] - len(prompt)}
        if lengths != {n}:
            raise SystemExit(f"decoders stopped early: new-token counts {sorted(lengths)}, expected {n}")
        for call in calls.values():
            call()  # warm-up
        times = {name: [] for name in calls}
        for _ in range(args.repeats):
            for name, call in calls.items():
                times[name].append(time_ms(call, dev))
        rows.append((batch, {name: 1000 * batch * n / statistics.median(t) for name, t in times.items()}))

    print(f"Caption decoding, {n} new tokens a caption, greedy, device {dev}, median of {args.repeats}.")
    print(f"LM {lm_config['width']} wide x {lm_config['depth']} blocks, vocabulary {lm_config['vocab_size']}; ours")
    depth, width, heads = (gats_config[k] for k in ("depth", "width", "heads"))
    print(f"also runs a 256-code image step and {depth} GATS layers (width {width}, {heads} heads) at every token")
    print()
    print("| batch | ours, cache tok/s | ours, no cache tok/s | GPT-2 tok/s | cache / no cache | ours / GPT-2 |")
    print("|---:|---:|---:|---:|---:|---:|")
    for batch, r in rows:
        print(
            f"| {batch} | {r['cache']:.0f} | {r['no cache']:.0f} | {r['gpt2']:.0f} | "
            f"{r['cache'] / r['no cache']:.1f}x | {r['cache'] / r['gpt2']:.2f} |"
        )
    print()
    print(f"caption_speed ours / GPT-2 at batch 1: {rows[0][1]['cache'] / rows[0][1]['gpt2']:.2f} (goal >= 1.0)")


if __name__ == "__main__":
    main()
