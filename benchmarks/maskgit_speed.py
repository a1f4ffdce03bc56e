"""MaskGIT decoding vs token-by-token decoding of the same image with the same model (section 5).

Both decoders run the prompt through the frozen LM once, in a ``Session``, then evaluate the
uncommitted image step (the vision model attends over the whole image at once, so neither has a
KV cache for the image):

- MaskGIT: ``ViT.generate`` with T iterations (default 8), each one image-step evaluation that
  fixes a cosine-schedule share of the masked codes.
- Token by token: 256 evaluations, each fixing the next code in raster order (greedy), the other
  codes still ``[MASK]``: what an autoregressive decoder of the same model costs.

Guidance off in both (λ = 0), one prompt per image, batch sizes 1 and 8, ``torch.inference_mode``.
Each row: median milliseconds per batch over the repeats, timed in turns so load changes hit both
decoders alike. The model is a text-to-image checkpoint (default: the shipped bimodal model, else
the shipped ViT); its weights do not change the cost.
"""

from __future__ import annotations

import argparse
import functools
import statistics
from pathlib import Path

import torch
from timing import time_ms

from gats_mm.inference.text_to_image import encode_prompts
from gats_mm.models.bimodal import load_model
from gats_mm.models.vit import IMAGE, MASK_CODE, TEXT, ViT

ROOT = Path(__file__).resolve().parents[1]
PROMPT = "An image of a red cube in the top left corner."


def token_by_token(model: ViT, text: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Greedy raster-order decoding of one image per caption: text, mask [B, L] -> codes [B, N]."""
    b, length = text.shape
    session = model.model.session(b, outputs=(IMAGE,))
    session.step({TEXT: text}, steps={TEXT: torch.arange(length, device=text.device)}, mask={TEXT: mask})
    codes = torch.full((b, model.image_tokens), MASK_CODE, device=text.device)
    for i in range(model.image_tokens):
        hidden = session.step({IMAGE: codes}, step=length, commit=False)[IMAGE]
        codes[:, i] = model.image_logits(hidden[:, i]).argmax(-1)
    return codes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    default = ROOT / "checkpoints" / "tiny" / "bimodal"
    parser.add_argument("--checkpoint", type=Path, default=default if default.is_dir() else default.with_name("vit"))
    parser.add_argument("--iterations", type=int, default=8, help="MaskGIT iterations T")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.manual_seed(0)
    model = load_model(args.checkpoint).to(args.device)

    rows = []
    for batch in (1, 8):
        text, mask = (t.to(args.device) for t in encode_prompts(model, [PROMPT] * batch))
        maskgit = functools.partial(
            model.generate, text, mask, iterations=args.iterations, generator=torch.Generator(args.device)
        )
        serial = functools.partial(torch.inference_mode()(token_by_token), model, text, mask)
        maskgit(), serial()  # warm-up
        times = {"maskgit": [], "serial": []}
        for _ in range(args.repeats):
            times["maskgit"].append(time_ms(maskgit, args.device))
            times["serial"].append(time_ms(serial, args.device))
        rows.append((batch, statistics.median(times["maskgit"]), statistics.median(times["serial"])))

    n = model.image_tokens
    print(f"{args.checkpoint.name}: one image of {n} codes per caption, guidance off, device {args.device}, ")
    print(f"median of {args.repeats}; MaskGIT {args.iterations} image-step evaluations, token by token {n}")
    print()
    print("| batch | MaskGIT ms | token-by-token ms | MaskGIT images/s | speed-up |")
    print("|---:|---:|---:|---:|---:|")
    for batch, fast, slow in rows:
        print(f"| {batch} | {fast:.1f} | {slow:.1f} | {1000 * batch / fast:.1f} | {slow / fast:.1f}x |")
    print()
    print(f"maskgit_speed speed-up at batch 1: {rows[0][2] / rows[0][1]:.1f}x (goal >= 6x)")


if __name__ == "__main__":
    main()
