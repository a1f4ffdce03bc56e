"""Small builders shared by the tests."""

from __future__ import annotations

import torch

from gats_mm import GATS, Composite, Modality, Transformer


def randomize_scatter(gats_or_layer, std: float = 0.3) -> None:
    """Give every GATS parameter random values so the layer does real work (a fresh GATS is the
    identity: its readouts are zero)."""
    generator = torch.Generator().manual_seed(1234)
    with torch.no_grad():
        for p in gats_or_layer.parameters():
            p.copy_(torch.randn(p.shape, generator=generator) * std)


def three_streams(contexts=(None, 2, 3), gats_contexts=(4, 6, 3), steered=(False, True, True), seed=0):
    """A text LM (ids), a vision model (ids) and an action model (embeddings) joined by a
    2-layer GATS with random weights. Returns (model, components)."""
    torch.manual_seed(seed)
    lm = Transformer(vocab_size=50, width=32, depth=3, heads=4, context=contexts[0])
    vit = Transformer(vocab_size=40, width=24, depth=2, heads=2, context=contexts[1])
    act = Transformer(vocab_size=None, width=16, depth=2, heads=2, context=contexts[2])
    gats = GATS(
        [
            Modality("text", width=32, context=gats_contexts[0], steered=steered[0]),
            Modality("image", width=24, context=gats_contexts[1], steered=steered[1]),
            Modality("action", width=16, context=gats_contexts[2], steered=steered[2]),
        ],
        depth=2,
        width=16,
        heads=2,
        mlp_width=32,
    )
    randomize_scatter(gats)
    return Composite({"text": lm, "image": vit, "action": act}, gats), {"text": lm, "image": vit, "action": act}


def agent_episode(batch: int, env_steps: int, text_len: int = 5, frame: int = 4, actions: int = 2, seed: int = 0):
    """Inputs and steps of an agent-like episode: an instruction at steps 0..text_len-1 (one per
    token), then per environment step a frame and some action embeddings sharing that step."""
    g = torch.Generator().manual_seed(seed)
    first = text_len
    inputs = {
        "text": torch.randint(0, 50, (batch, text_len), generator=g),
        "image": torch.randint(0, 40, (batch, env_steps * frame), generator=g),
        "action": torch.randn(batch, env_steps * actions, 16, generator=g),
    }
    steps = {
        "text": torch.arange(text_len),
        "image": torch.arange(first, first + env_steps).repeat_interleave(frame),
        "action": torch.arange(first, first + env_steps).repeat_interleave(actions),
    }
    return inputs, steps
