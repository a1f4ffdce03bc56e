"""HuggingFace models as GATS components (gats_mm.models.hf): identity at init against the models' own
hidden states, streaming, and MiniLM steering our vision model."""

import numpy as np
import pytest
import torch
import transformers

from gats_mm import GATS, Composite, Modality, Transformer
from gats_mm.core.maskgit import mask_tokens, maskgit_loss
from gats_mm.models.hf import minilm, wrap
from gats_mm.models.vit import CODEBOOK, MASK_CODE, vision_model
from gats_mm.train.text_image import image_codes
from gats_mm.world.dataset import build
from gats_mm.world.language import caption


def gpt2(seed=0):
    torch.manual_seed(seed)
    config = transformers.GPT2Config(vocab_size=50, n_positions=32, n_embd=32, n_layer=3, n_head=4)
    return transformers.GPT2LMHeadModel(config).eval()


def bert(seed=0):
    torch.manual_seed(seed)
    config = transformers.BertConfig(
        vocab_size=60, hidden_size=32, num_hidden_layers=3, num_attention_heads=4, intermediate_size=64
    )
    return transformers.BertModel(config).eval()


def batch(vocab, lengths=(7, 4), seed=0):
    g = torch.Generator().manual_seed(seed)
    ids = torch.randint(1, vocab, (len(lengths), max(lengths)), generator=g)
    mask = torch.arange(max(lengths))[None] < torch.tensor(lengths)[:, None]
    return ids.masked_fill(~mask, 0), mask


def with_fresh_gats(component, steered=True):
    """A composite of the wrapped model and a small vision Transformer through a fresh GATS."""
    torch.manual_seed(1)
    other = Transformer(vocab_size=20, width=16, depth=2, heads=2)
    gats = GATS(
        [Modality("text", component.width, context=16, steered=steered), Modality("image", 16, context=4)],
        depth=2,
        width=16,
        heads=2,
    )
    return Composite({"text": component, "image": other}, gats, frozen=("text",))


@pytest.mark.parametrize("make", [gpt2, bert])
def test_a_composite_with_a_fresh_gats_reproduces_the_models_hidden_states(make):
    model = make()
    ids, mask = batch(model.config.vocab_size)
    with torch.no_grad():
        own = model(input_ids=ids, attention_mask=mask.long(), output_hidden_states=True)
        hidden = own.hidden_states[-1]
        component = wrap(model)
        steps = torch.zeros(ids.shape[1], dtype=torch.long) if make is bert else None  # BERT: one step
        alone = component(ids, steps=steps, mask=mask)
        composite = with_fresh_gats(component)
        out = composite(
            {"text": ids, "image": torch.randint(0, 20, (2, 4))},
            steps={"text": steps if steps is not None else torch.arange(ids.shape[1]), "image": torch.full((4,), 9)},
            mask={"text": mask},
        )["text"]
    assert (alone[mask] - hidden[mask]).abs().max() < 1e-5
    assert (out[mask] - hidden[mask]).abs().max() < 1e-5
    assert not any(p.requires_grad for p in model.parameters())


def test_the_wrapper_changes_nothing_of_the_model():
    model = gpt2()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    component = wrap(model)
    component.train()  # a composite in training mode must not switch the model's dropout on
    assert type(model) is transformers.GPT2LMHeadModel and not model.training
    assert component.model is model.transformer
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert set(component.state_dict()) == {f"model.{k}" for k in model.transformer.state_dict()}  # each tensor once


def test_a_wrapped_gpt2_streams_token_by_token_as_its_parallel_pass():
    composite = with_fresh_gats(wrap(gpt2()))
    with torch.no_grad():
        for p in composite.gats.parameters():  # a trained-looking GATS: updates are not zero
            p.add_(torch.randn_like(p) * 0.1)
        ids, _ = batch(50, lengths=(6, 6))
        image = torch.randint(0, 20, (2, 2))
        parallel = composite(
            {"text": ids, "image": image},
            steps={"text": torch.arange(6), "image": torch.tensor([2, 4])},
        )
        session = composite.session(2)
        pieces = {"text": [], "image": []}
        for t in range(6):
            frame = {"image": image[:, t // 2 - 1 : t // 2]} if t in (2, 4) else {}
            out = session.step({"text": ids[:, t : t + 1], **frame}, step=t)
            for m, h in out.items():
                pieces[m].append(h)
    for m in pieces:
        assert (torch.cat(pieces[m], dim=1) - parallel[m]).abs().max() < 1e-5


def test_unsupported_models_and_too_long_streams_are_refused():
    with pytest.raises(TypeError, match="BertModel and GPT2Model"):
        wrap(torch.nn.Linear(2, 2))
    component = wrap(gpt2())
    with pytest.raises(ValueError, match="32 positions"):
        component(torch.ones(1, 33, dtype=torch.long))


@pytest.fixture(scope="module")
def mini():
    return minilm()


def test_minilm_identity_at_init_against_its_own_outputs(mini):
    model, tokenizer = mini
    ids, mask = tokenizer(["An image of a red star in the top left corner.", "push the blue moon to the left"])
    with torch.no_grad():
        own = model(input_ids=ids, attention_mask=mask.long()).last_hidden_state
        component = wrap(model)
        out = with_fresh_gats(component)(
            {"text": ids, "image": torch.randint(0, 20, (2, 4))},
            steps={"text": torch.zeros(ids.shape[1], dtype=torch.long), "image": torch.ones(4, dtype=torch.long)},
            mask={"text": mask},
        )["text"]
    assert component.width == 384 and component.depth == 6
    assert (out[mask] - own[mask]).abs().max() < 1e-5


def test_a_small_gats_with_minilm_frozen_steering_our_vision_model_lowers_the_maskgit_loss(mini, tmp_path):
    model, tokenizer = mini
    data = build(tmp_path / "data", images=16, seed=0, workers=1, progress=False)
    codes, scenes = image_codes(data, progress=False)
    rng = np.random.default_rng(0)
    text, text_mask = tokenizer([caption(s, rng) for s in scenes])
    targets = torch.from_numpy(codes).long()
    torch.manual_seed(0)
    inputs, masked = mask_tokens(targets, MASK_CODE)
    vision = vision_model(width=32, depth=2, heads=2)
    gats = GATS(
        [Modality("text", 384, context=32), Modality("image", 32, context=256, steered=True)],
        depth=2,
        width=32,
        heads=2,
    )
    composite = Composite({"text": wrap(model), "image": vision}, gats, frozen=("text",))
    steps = {"text": torch.zeros(text.shape[1], dtype=torch.long), "image": torch.ones(256, dtype=torch.long)}

    def loss():
        hidden = composite({"text": text, "image": inputs}, steps=steps, mask={"text": text_mask})["image"]
        return maskgit_loss(hidden @ vision.tokens.weight[:CODEBOOK].T, targets, masked)

    trained = [p for p in composite.parameters() if p.requires_grad]
    assert trained and not any(p.requires_grad for p in model.parameters())
    optimizer = torch.optim.Adam(trained, lr=3e-3)
    first = loss()
    for _ in range(8):
        optimizer.zero_grad()
        value = loss()
        value.backward()
        optimizer.step()
    assert loss().item() < first.item() - 0.5
    assert all(bool(layer.readout["image"].weight.abs().sum() > 0) for layer in gats.layers)  # GATS trained too
