"""The paper preset's GATS sizes against the paper's parameter counts, built on the
meta device (no memory is allocated)."""

import pytest
import torch

from gats_mm.agent.policy import action_model
from gats_mm.core.transformer import Transformer
from gats_mm.models.bimodal import bimodal_gats
from gats_mm.models.presets import PRESETS, preset
from gats_mm.models.vit import vision_model, vit_gats


def count(module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize(
    "part, build, paper",
    [
        ("vit_gats", vit_gats, 124e6),  # section 5.3: "124 million GATS parameters" (ViT pretraining)
        ("bimodal_gats", bimodal_gats, 988e6),  # "988 million GATS parameters" (the bimodal model)
    ],
)
def test_paper_gats_sizes_match_the_paper(part, build, paper):
    """Component widths assumed: the LM 2048 wide (GPT-3 XL's shape for the 1.3B LM), the
    ViT-8.5B 4096 wide (the paper's table); 256 image codes, a 64-token text window."""
    lm, vision = preset("paper", "lm"), preset("paper", "vision")
    with torch.device("meta"):
        gats = build(lm["width"], vision["width"], **preset("paper", part))
    assert abs(count(gats) - paper) / paper < 0.15, count(gats)


def test_paper_component_sizes():
    """The vision tables built as given: ViT-8.5B's vision module comes to 8.6B parameters (the
    paper's text says 7.0B of vision model, 1.3B of LM: the two do not agree; we follow the
    table), ViT-2.7B's to 1.5B, which with the 1.3B LM makes its 2.7B."""
    with torch.device("meta"):
        big, small = vision_model(**preset("paper", "vision")), vision_model(**preset("paper", "vision_2_7b"))
        lm = Transformer(vocab_size=32_000, **preset("paper", "lm"))
    assert abs(count(lm) - 1.3e9) / 1.3e9 < 0.15, count(lm)
    assert abs(count(big) - 8.5e9) / 8.5e9 < 0.15, count(big)
    assert abs(count(small) + count(lm) - 2.7e9) / 2.7e9 < 0.15, count(small)


def test_paper_action_model_is_the_image_agents_table():
    """The "Action module hyperparameters" table, image agent: 24 blocks, 32 heads, width 1024,
    MLP 6144."""
    with torch.device("meta"):
        actor = action_model(**preset("paper", "actor"))
    assert len(actor.blocks) == 24
    block = actor.blocks[0]
    assert (block.attn.heads, block.mlp[0].in_features, block.mlp[0].out_features) == (32, 1024, 6144)


def test_unknown_presets_are_refused():
    assert set(PRESETS) == {"tiny", "paper"}
    with pytest.raises(ValueError, match="unknown preset"):
        preset("huge", "lm")
    with pytest.raises(ValueError, match="has no"):
        preset("tiny", "vision_2_7b")
