"""A short tour: three components joined by GATS, what each part does, measured on the spot.

A frozen language model reads an instruction; a frozen vision model sees a frame per step (its
context is the last 4 frames); an action model, trained from scratch, gets learned input
embeddings per step. GATS gathers from all three and steers vision and action (paper section
2.5, Figure 5). The action model cannot see the instruction except through GATS, so learning to
tell which of four instructions was given from the action outputs shows information crossing
models.
"""

from __future__ import annotations

import time

import torch
import torch.nn.functional as F
from torch import nn

from gats_mm import GATS, Composite, Modality, Transformer


def build(seed: int = 0) -> Composite:
    torch.manual_seed(seed)
    components = {
        "text": Transformer(vocab_size=64, width=64, depth=6, heads=4),
        "image": Transformer(vocab_size=32, width=48, depth=4, heads=4, context=4),
        "action": Transformer(vocab_size=None, width=32, depth=2, heads=2, context=4),
    }
    gats = GATS(
        [
            Modality("text", width=64, context=8, steered=False),
            Modality("image", width=48, context=16, steered=True),
            Modality("action", width=32, context=8, steered=True),
        ],
        depth=2,
        width=32,
        heads=4,
    )
    return Composite(components, gats, placement="even", frozen=("text", "image"))


INSTRUCTIONS = torch.randint(0, 64, (4, 8), generator=torch.Generator().manual_seed(0))


def episode(batch: int, env_steps: int, generator: torch.Generator):
    """One of four 8-token instructions (steps 0..7), then per environment step a random
    16-token frame and 8 action-input slots. Returns inputs, steps and the instruction's class."""
    labels = torch.randint(0, 4, (batch,), generator=generator)
    inputs = {"text": INSTRUCTIONS[labels], "image": torch.randint(0, 32, (batch, 16 * env_steps), generator=generator)}
    steps = {
        "text": torch.arange(8),
        "image": torch.arange(8, 8 + env_steps).repeat_interleave(16),
        "action": torch.arange(8, 8 + env_steps).repeat_interleave(8),
    }
    return inputs, steps, labels


def run(seed: int = 0, train_steps: int = 30) -> None:
    model = build(seed)
    action_inputs = nn.Parameter(torch.randn(8, 32) * 0.02)  # learned input tokens per step
    head = nn.Linear(32, 4)
    g = torch.Generator().manual_seed(seed)
    print("components (frozen ones are run, never trained):")
    for name, comp in model.components.items():
        n = sum(p.numel() for p in comp.parameters())
        frozen = "frozen" if not any(p.requires_grad for p in comp.parameters()) else "trained"
        ctx = f"context {comp.context} steps" if comp.context else "unbounded context"
        print(f"  {name:7s} {comp.depth} blocks, width {comp.width:3d}, {n:>8,} params, {frozen}, {ctx}")
        print(f"          GATS layers run after blocks {model.positions[name]}")
    print(
        f"GATS: {model.gats.depth} layers, width {model.gats.config['width']}, "
        f"{sum(p.numel() for p in model.gats.parameters()):,} params; steers "
        f"{[m.name for m in model.gats.modalities.values() if m.steered]}"
    )

    inputs, steps, labels = episode(16, 3, g)
    inputs["action"] = action_inputs.repeat(3, 1).expand(16, -1, -1)
    with torch.no_grad():
        out = model(inputs, steps)
        diffs = {n: (out[n] - model.components[n](inputs[n], steps[n])).abs().max().item() for n in out}
    print(
        "fresh GATS is the identity, max |composite - component alone|: "
        + ", ".join(f"{n} {d:.1e}" for n, d in diffs.items())
    )

    params = [p for p in model.parameters() if p.requires_grad] + [action_inputs, *head.parameters()]
    optimizer = torch.optim.Adam(params, lr=3e-3)
    start = time.perf_counter()
    for step in range(train_steps + 1):
        inputs, steps, labels = episode(32, 3, g)
        inputs["action"] = action_inputs.repeat(3, 1).expand(32, -1, -1)
        out = model(inputs, steps)
        loss = F.cross_entropy(head(out["action"].mean(1)), labels)
        if step in (0, train_steps):
            print(
                f"step {step:3d}: instruction-class loss {loss.item():.3f} (chance {torch.log(torch.tensor(4.0)):.3f})"
            )
        if step < train_steps:
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    print(f"trained GATS + action model for {train_steps} steps in {time.perf_counter() - start:.1f} s")

    inputs, steps, labels = episode(64, 3, g)
    inputs["action"] = action_inputs.repeat(3, 1).expand(64, -1, -1)
    with torch.inference_mode():
        out = model(inputs, steps)
        accuracy = (head(out["action"].mean(1)).argmax(-1) == labels).float().mean().item()
        text_alone = model.components["text"](inputs["text"], steps["text"])
        print(f"instruction recognised from action outputs on fresh episodes: {accuracy:.0%} (chance 25%)")
        print(f"unsteered text stream bit-identical to the LM alone: {torch.equal(out['text'], text_alone)}")
        session = model.session(batch_size=64)
        streamed = {"text": [session.step({"text": inputs["text"]}, steps={"text": steps["text"]})["text"]]}
        for t in range(3):
            chunk = {
                "image": inputs["image"][:, 16 * t : 16 * (t + 1)],
                "action": inputs["action"][:, 8 * t : 8 * (t + 1)],
            }
            for n, o in session.step(chunk, step=8 + t).items():
                streamed.setdefault(n, []).append(o)
        worst = max((torch.cat(streamed[n], 1) - out[n]).abs().max().item() for n in out)
        print(
            f"streaming session, one environment step at a time: max |streamed - parallel| = {worst:.1e}; "
            f"cached key columns {session.cache_size()}"
        )
