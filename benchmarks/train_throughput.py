"""Training throughput per stage: achieved FLOP/s of one optimiser step over this machine's
matmul FLOP/s, both measured in the same run.

Each stage takes the shipped (tiny) sizes and the batch its recipe uses, on random inputs of the
recipe's shapes: ``lm`` (64 texts of 48 tokens), ``vq`` (32 images), ``vit`` (32 captions of 40
tokens and 256 masked codes; the LM frozen), ``bimodal`` (the same batch through both passes).
FLOPs of a step (forward, backward, Adam) are counted by ``torch.utils.flop_counter`` (matmuls
and attention; the counter has no formula for PyTorch's CPU attention kernel, so the CUDA
kernels' formulas are given it here), with :func:`gats_mm.core.gats.attention`'s zero-padding of
narrow heads turned off: the padded channels are work the machine does, not work the model needs.
The machine's rate is that of a float32 square matmul (side ``--matmul``, default 1024), timed
right after each of the ``--repeats`` timed steps (after a warm-up), so that a shared machine's
changing speed meets both alike: the share is the median over the repeats of (the step's FLOP/s /
the matmul's just after it). The best matmul of the run is printed too.
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Callable

import torch
from timing import processor, time_ms
from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count, sdpa_flop_count

from gats_mm.core import gats
from gats_mm.core.maskgit import mask_tokens, maskgit_loss
from gats_mm.core.transformer import Transformer
from gats_mm.models.bimodal import swap
from gats_mm.models.language_model import next_token_loss, tied_logits
from gats_mm.models.presets import preset
from gats_mm.models.vit import CODEBOOK, MASK_CODE, ViT, vision_model, vit_gats
from gats_mm.models.vq import GRIDS, VQTokenizer, reconstruction_loss


def stages(device: str) -> dict[str, tuple[torch.nn.Module, Callable[[], torch.Tensor]]]:
    """name -> (model, a function computing one batch's loss)."""
    g = torch.Generator().manual_seed(0)
    lm = Transformer(vocab_size=256, **preset("tiny", "lm")).to(device)
    ids = torch.randint(3, 256, (64, 48), generator=g).to(device)
    vq = VQTokenizer(GRIDS[16]).to(device)
    images = torch.randint(0, 256, (32, 64, 64, 3), dtype=torch.uint8, generator=g).to(device)

    def vq_loss() -> torch.Tensor:
        reconstruction, _, commit = vq(images)
        return reconstruction_loss(reconstruction, VQTokenizer.to_float(images)) + commit

    def tiny_vit() -> ViT:  # its own vision model each: the swap freezes the one it is given
        frozen, vision = Transformer(vocab_size=256, **preset("tiny", "lm")), vision_model(**preset("tiny", "vision"))
        return ViT(frozen, vision, vit_gats(frozen.width, vision.width, **preset("tiny", "vit_gats"))).to(device)

    vit, bimodal = tiny_vit(), swap(tiny_vit(), **preset("tiny", "bimodal_gats")).to(device)
    text = torch.randint(3, 256, (32, 40), generator=g).to(device)
    text_mask = torch.ones_like(text, dtype=torch.bool)
    codes = torch.randint(0, CODEBOOK, (32, 256), generator=g).to(device)
    inputs, masked = mask_tokens(codes, MASK_CODE, torch.Generator(device=device).manual_seed(0))
    keep = torch.zeros(32, dtype=torch.bool, device=device)

    def bimodal_loss() -> torch.Tensor:
        image = maskgit_loss(bimodal(text, text_mask, inputs, keep), codes, masked)
        return image + next_token_loss(bimodal.caption_logits(codes, text, text_mask), text, text_mask)

    return {
        "lm": (lm, lambda: next_token_loss(tied_logits(lm, lm(ids)), ids, torch.ones_like(ids, dtype=torch.bool))),
        "vq": (vq, vq_loss),
        "vit": (vit, lambda: maskgit_loss(vit(text, text_mask, inputs, keep), codes, masked)),
        "bimodal": (bimodal, bimodal_loss),
    }


ATTENTION_FLOPS = {  # (query, key, value[, ...]) shapes -> FLOPs, as the counter's formulas for CUDA
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: lambda q, k, v, *_, **__: sdpa_flop_count(q, k, v),
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward: (
        lambda grad, q, k, v, *_, **__: sdpa_backward_flop_count(grad, q, k, v)
    ),
}


def counted_flops(step: Callable[[], None]) -> int:
    """FLOPs of one call of ``step``, narrow heads unpadded (see the module's docstring)."""
    padding, gats.CPU_MIN_HEAD_WIDTH = gats.CPU_MIN_HEAD_WIDTH, 0
    try:
        with FlopCounterMode(display=False, custom_mapping=ATTENTION_FLOPS) as counter:
            step()
    finally:
        gats.CPU_MIN_HEAD_WIDTH = padding
    return counter.get_total_flops()


def step_fn(model: torch.nn.Module, loss: Callable[[], torch.Tensor]) -> Callable[[], None]:
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        loss().backward()
        optimizer.step()

    return step


def matmul_flops(device: str, n: int) -> Callable[[], float]:
    """A function timing one float32 n x n matmul, returning its FLOP/s."""
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    a @ b
    return lambda: 2 * n**3 / (time_ms(lambda: a @ b, device) / 1000)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--matmul", type=int, default=1024, help="side of the rate-measuring matmul")
    args = parser.parse_args()
    torch.manual_seed(0)
    matmul = matmul_flops(args.device, args.matmul)
    rows, rates = [], []
    for name, (model, loss) in stages(args.device).items():
        step = step_fn(model, loss)
        step()  # warm-up (Adam's state, allocator)
        flops = counted_flops(step)
        times, shares = [], []
        for _ in range(args.repeats):
            times.append(time_ms(step, args.device))
            rates.append(matmul())
            shares.append(flops / (times[-1] / 1000) / rates[-1])
        ms = statistics.median(times)
        rows.append((name, flops, ms, flops / (ms / 1000), statistics.median(shares)))
    print(
        f"Training throughput, device {args.device} ({processor(args.device)}), torch {torch.__version__}, "
        f"threads {torch.get_num_threads()}"
    )
    print(
        f"float32 matmul {args.matmul}^3 after each step: median {statistics.median(rates) / 1e9:.1f}, "
        f"best {max(rates) / 1e9:.1f} GFLOP/s"
    )
    print()
    print("| stage | GFLOP a step | ms a step | achieved GFLOP/s | of the matmul after each | of the best matmul |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, flops, ms, rate, share in rows:
        print(f"| {name} | {flops / 1e9:.2f} | {ms:.0f} | {rate / 1e9:.1f} | {share:.0%} | {rate / max(rates):.0%} |")


if __name__ == "__main__":
    main()
