"""Model sizes by name: ``tiny``, what ships here and trains on 2 CPU cores in minutes,
and ``paper``, the paper's Supplementary tables ("ViT vision module", "ViT GATS module", "Action
module" and "Agent GATS module" hyperparameters; the image agent's columns).

Each preset gives keyword arguments: ``lm`` for the language model :class:`Transformer`,
``vision`` for :func:`gats_mm.models.vit.vision_model`, ``vit_gats`` for the ViT pretraining GATS
(:func:`gats_mm.models.vit.vit_gats`), ``bimodal_gats`` for the GATS the swap trains
(:func:`gats_mm.models.bimodal.bimodal_gats`), ``agent_gats`` for the image agent's and ``actor`` for
its action model (:func:`gats_mm.agent.policy.action_model`).

What the paper does not give is assumed, and named here: its 1.3B language model's shape
(GPT-3 XL's: 24 blocks, width 2048, 16 heads, MLP 8192), the image as 16 x 16 = 256 VQ codes
(ours) and the GATS text window of 64 tokens (ours). ``ViT-8.5B`` is the vision model of the
bimodal model; ``vision_2_7b`` is the smaller ``ViT-2.7B``.
"""

from __future__ import annotations

PRESETS: dict[str, dict[str, dict]] = {
    "tiny": {
        "lm": {"width": 128, "depth": 4, "heads": 4},
        "vision": {"width": 128, "depth": 4, "heads": 4},
        "vit_gats": {"depth": 2, "width": 64, "heads": 4},
        "bimodal_gats": {"depth": 2, "width": 128, "heads": 16},  # 16 heads: docs/swap.md
        "agent_gats": {"depth": 2, "width": 64, "heads": 4},
        "actor": {"width": 64, "depth": 4, "heads": 4},
    },
    "paper": {
        "lm": {"width": 2048, "depth": 24, "heads": 16, "mlp_width": 8192},  # assumed (see above)
        "vision": {"width": 4096, "depth": 32, "heads": 32, "mlp_width": 24576},  # ViT-8.5B
        "vision_2_7b": {"width": 2304, "depth": 18, "heads": 18, "mlp_width": 13824},  # ViT-2.7B
        "vit_gats": {"depth": 12, "width": 512, "heads": 8, "mlp_width": 3072},
        "bimodal_gats": {"depth": 12, "width": 2048, "heads": 16, "mlp_width": 12288},
        "agent_gats": {"depth": 18, "width": 512, "heads": 8, "mlp_width": 3072},
        "actor": {"width": 1024, "depth": 24, "heads": 32, "mlp_width": 6144},  # the image agent's
    },
}


def preset(name: str, part: str) -> dict:
    """The keyword arguments of ``part`` in preset ``name`` (a copy)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    if part not in PRESETS[name]:
        raise ValueError(f"preset {name!r} has no {part!r}; it has {sorted(PRESETS[name])}")
    return dict(PRESETS[name][part])


def sized(name: str, part: str, **given: int | None) -> dict:
    """Preset ``name``'s sizes of ``part``, with the sizes a user gave (not None) instead."""
    return preset(name, part) | {k: v for k, v in given.items() if v is not None}
