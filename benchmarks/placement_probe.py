"""Why text-to-image learns the row before the column (section 5.2).

Both the ViT and the bimodal model learn to draw a prompted block in its row long before its
column (`eval t2i`'s ``placement``). This isolates the read that drawing needs: one fresh GATS
layer over the frozen LM's states of "An image of a {colour} {shape} at the {cell}." and the
frozen vision model's states of a fully masked image (both as a GATS layer after their second
blocks gathers them, `placement="paper"`), and a linear map of each updated patch to a logit,
trained with binary cross-entropy to say whether the patch lies in the prompted cell. Every 25
steps, on held-out prompts (a quarter of the 324), the share of the predicted mass that falls in
the prompted row and in the prompted column (chance 1/3, as ``placement``). Prints at which step
each first reaches 0.9.

``--transposed`` swaps the image's axes in the target: the row word ("top", "middle", "bottom")
then names the column. If the lag follows the image's raster order it stays with the column; if
it follows the words it moves to the row.
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F
from torch import nn

from gats_mm.core.gats import layouts_for
from gats_mm.core.transformer import Transformer
from gats_mm.inference.text_to_image import encode_prompts
from gats_mm.models.bimodal import bimodal_gats
from gats_mm.models.vit import IMAGE, MASK_CODE, TEXT, ViT
from gats_mm.world.description import CELLS, COLORS, SHAPES

EVERY = 25
BATCH = 32


def below_gats(component: Transformer, ids: torch.Tensor, steps: torch.Tensor, mask: torch.Tensor | None, blocks: int):
    """ids [B, T] -> the component's residual stream after ``blocks`` blocks [B, T, D]."""
    layout = layouts_for({"s": ids}, {"s": steps}, None if mask is None else {"s": mask})["s"]
    x, context = component.embed(ids, layout), component.attention_context(layout, layout)
    for block in component.blocks[:blocks]:
        x, _ = block(x, context)
    return x


class Placer(nn.Module):
    """One GATS layer over (prompt, masked image) and a per-patch logit of "in the prompted cell"."""

    def __init__(self, text_width: int, image_width: int, width: int, heads: int, grid: int):
        super().__init__()
        self.layer = bimodal_gats(text_width, image_width, depth=1, width=width, heads=heads, image_grid=grid).layers[0]
        self.head = nn.Linear(image_width, 1)

    def forward(self, text: torch.Tensor, mask: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        """text [B, L, Dt], mask [B, L], image [B, N, Di] -> logits [B, N]."""
        length, tokens = text.shape[1], image.shape[1]
        xs = {TEXT: text, IMAGE: image}
        steps = {TEXT: torch.arange(length), IMAGE: torch.full((tokens,), length)}
        out, _ = self.layer.run(xs, layouts_for(xs, steps, {TEXT: mask}))
        return self.head(out[IMAGE]).squeeze(-1)


def run(features, args, heads: int, transposed: bool, seed: int) -> tuple[list[tuple[float, float]], float]:
    """Train one probe; returns (row share, column share) every ``EVERY`` steps and its seconds."""
    text, mask, image, rows, columns, grid = features
    torch.manual_seed(seed)
    probe = Placer(text.shape[-1], image.shape[-1], args.width, heads, grid)
    optimizer = torch.optim.Adam(probe.parameters(), lr=args.lr)
    patch = torch.arange(grid * grid)
    patch_row, patch_column = patch // grid * 3 // grid, patch % grid * 3 // grid
    if transposed:
        patch_row, patch_column = patch_column, patch_row
    in_row, in_column = patch_row[None] == rows[:, None], patch_column[None] == columns[:, None]  # [P, N]
    target = (in_row & in_column).float()
    order = torch.randperm(len(rows), generator=torch.Generator().manual_seed(0))
    train, held = order[: len(rows) * 3 // 4], order[len(rows) * 3 // 4 :]
    g, curve, start = torch.Generator().manual_seed(seed), [], time.perf_counter()
    for step in range(1, args.steps + 1):
        batch = train[torch.randint(len(train), (BATCH,), generator=g)]
        logits = probe(text[batch], mask[batch], image.expand(BATCH, -1, -1))
        loss = F.binary_cross_entropy_with_logits(logits, target[batch])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % EVERY == 0:
            with torch.no_grad():
                mass = torch.sigmoid(probe(text[held], mask[held], image.expand(len(held), -1, -1)))
                mass = mass / mass.sum(1, keepdim=True)
                curve.append(tuple(float((mass * region[held]).sum(1).mean()) for region in (in_row, in_column)))
    return curve, time.perf_counter() - start


def first_reaching(values: list[float], level: float) -> str:
    return next((str((k + 1) * EVERY) for k, v in enumerate(values) if v >= level), f"> {len(values) * EVERY}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vit", default="checkpoints/tiny/vit", help="the ViT whose LM and vision model are read")
    parser.add_argument("--heads", type=int, nargs="+", default=[4, 8, 16], help="GATS heads of each probe")
    parser.add_argument("--width", type=int, default=128, help="GATS width (the bimodal model's)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--transposed", action="store_true", help="also run each probe with the image's axes swapped")
    args = parser.parse_args()
    vit = ViT.from_pretrained(args.vit).eval()
    cases = [(r, c, f"An image of a {colour} {shape} at the {name}.") for r, names in enumerate(CELLS)
             for c, name in enumerate(names) for colour in COLORS for shape in SHAPES]  # fmt: skip
    grid = vit.vision.config["patch_grid"]
    with torch.no_grad():
        ids, mask = encode_prompts(vit, [prompt for *_, prompt in cases])
        text = below_gats(vit.lm, ids, torch.arange(ids.shape[1]), mask, vit.model.positions[TEXT][0])
        masked = torch.full((1, grid * grid), MASK_CODE)
        image_steps = torch.zeros(grid * grid, dtype=torch.long)
        image = below_gats(vit.vision, masked, image_steps, None, vit.model.positions[IMAGE][0])
    rows, columns = torch.tensor([r for r, *_ in cases]), torch.tensor([c for _, c, _ in cases])
    features = (text, mask, image, rows, columns, grid)
    print(f"{len(cases)} prompts (a quarter held out), GATS width {args.width}, lr {args.lr}, batch {BATCH}")
    print("held-out share of the mass in the prompted row / column every 25 steps; the step each first reaches 0.9\n")
    print("| heads | axes | seed | row word: 0.9 at | column word: 0.9 at | row / column shares | s |")
    print("|---:|---|---:|---:|---:|---|---:|")
    for heads in args.heads:
        for transposed in (False, True) if args.transposed else (False,):
            for seed in args.seeds:
                curve, seconds = run(features, args, heads, transposed, seed)
                row, column = zip(*curve, strict=True)
                shares = " ".join(f"{r:.2f}/{c:.2f}" for r, c in curve)
                axes = "transposed" if transposed else "as drawn"
                print(f"| {heads} | {axes} | {seed} | {first_reaching(row, 0.9)} | {first_reaching(column, 0.9)} | "
                      f"{shares} | {seconds:.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
