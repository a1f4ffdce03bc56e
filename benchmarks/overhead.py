"""Overhead of GATS over its frozen components, at the paper's proportions (sections 2.3 and 3).

Two frozen components, ``Transformer(width=768, depth=12, heads=12)``: "text" (unsteered, N = 32
in GATS) and "image" (steered, N = 64). A GATS of 4 layers, width 256, 8 heads, MLP 1024, placed
with ``placement="paper"`` (after blocks 3, 6, 9, 11). Input: batch 4, a 32-token caption (one step
per token, steps 0..31) then a 256-token image (16 x 16 VQ codes) at step 32. Forward only, under
``torch.inference_mode``.

Rows: the two components run alone (``lm(ids, steps)`` + ``vit(ids, steps)``), the composite, and,
to show where the extra time goes, the 4 GATS layers alone on activations of the same shapes.
Each repeat times every row in turn, so drift in machine load hits all rows alike.

How to read it: the headline is composite / components; GATS is small (d = 256 vs 768), so the
paper's premise is that it adds little. Goal <= 1.10.
"""

from __future__ import annotations

import argparse
import statistics

import torch
from timing import time_ms

from gats_mm import GATS, Composite, Modality, Transformer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--text-len", type=int, default=32)
    parser.add_argument("--image-len", type=int, default=256)
    parser.add_argument("--vocab", type=int, default=8192)
    args = parser.parse_args()
    torch.manual_seed(0)
    dev, b = args.device, args.batch

    lm = Transformer(vocab_size=args.vocab, width=768, depth=12, heads=12)
    vit = Transformer(vocab_size=args.vocab, width=768, depth=12, heads=12)
    modalities = [Modality("text", width=768, context=32, steered=False), Modality("image", width=768, context=64)]
    gats = GATS(modalities, depth=4, width=256, heads=8, mlp_width=1024)
    model = Composite({"text": lm, "image": vit}, gats, placement="paper", frozen=("text", "image")).to(dev).eval()

    ids = {
        "text": torch.randint(args.vocab, (b, args.text_len), device=dev),
        "image": torch.randint(args.vocab, (b, args.image_len), device=dev),
    }
    steps = {
        "text": torch.arange(args.text_len, device=dev),
        "image": torch.full((args.image_len,), args.text_len, device=dev),
    }
    acts = {m: torch.randn(b, x.shape[1], 768, device=dev) for m, x in ids.items()}

    def components():
        lm(ids["text"], steps["text"])
        vit(ids["image"], steps["image"])

    def gats_alone():
        for layer in gats.layers:
            layer(acts, steps)

    rows = {
        "components alone (text + image)": components,
        "composite (components + GATS)": lambda: model(ids, steps),
        "4 GATS layers alone": gats_alone,
    }
    times = {name: [] for name in rows}
    with torch.inference_mode():
        for repeat in range(2 + args.repeats):  # the first 2 are warm-up
            for name, fn in rows.items():
                ms = time_ms(fn, dev)
                if repeat >= 2:
                    times[name].append(ms)
    ms = {name: statistics.median(t) for name, t in times.items()}
    base = ms["components alone (text + image)"]

    print(f"Forward, batch {b}, text {args.text_len} tokens (1 step each) + image {args.image_len} tokens (1 step);")
    print("components 768 wide x 12 blocks x 12 heads, frozen; GATS 4 layers x 256 wide, 8 heads, MLP 1024;")
    print(f"device {dev}, median of {args.repeats}")
    print()
    print("| what | ms | / components |")
    print("|---|---:|---:|")
    for name, value in ms.items():
        print(f"| {name} | {value:.1f} | {value / base:.3f} |")
    print()
    ratio = ms["composite (components + GATS)"] / base
    print(f"overhead composite/components: {ratio:.3f} (goal <= 1.10)")


if __name__ == "__main__":
    main()
