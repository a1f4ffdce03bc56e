import pytest
import torch

from gats_mm import Transformer


def test_later_steps_never_seen_and_same_step_bidirectional():
    torch.manual_seed(0)
    model = Transformer(vocab_size=30, width=16, depth=2, heads=2)
    ids = torch.randint(0, 30, (1, 6))
    steps = torch.tensor([0, 1, 1, 1, 2, 3])
    base = model(ids, steps)
    changed = ids.clone()
    changed[0, 4] = (ids[0, 4] + 1) % 30  # a token at step 2
    out = model(changed, steps)
    assert torch.equal(out[0, :4], base[0, :4])  # steps 0 and 1 never see step 2
    assert not torch.allclose(out[0, 5], base[0, 5])  # step 3 does
    changed = ids.clone()
    changed[0, 3] = (ids[0, 3] + 1) % 30  # last token of step 1
    out = model(changed, steps)
    assert not torch.allclose(out[0, 1], base[0, 1])  # earlier token of the same step sees it


def test_context_limit_counts_steps_of_the_stream():
    torch.manual_seed(0)
    model = Transformer(vocab_size=30, width=16, depth=2, heads=2, context=2)
    ids = torch.randint(0, 30, (1, 8))
    steps = torch.tensor([0, 0, 3, 3, 7, 7, 9, 9])  # four distinct steps, irregular gaps
    base = model(ids, steps)
    changed = ids.clone()
    changed[0, 0] = (ids[0, 0] + 1) % 30  # first step
    out = model(changed, steps)
    # With 2 blocks, information travels 2 * (2 - 1) steps: step 3 sees step 0, step 7 sees step 3
    # (which saw step 0), step 9 is beyond reach.
    assert not torch.allclose(out[0, 4], base[0, 4])
    assert torch.equal(out[0, 6:], base[0, 6:])


def test_embeddings_in_and_input_errors():
    model = Transformer(vocab_size=None, width=8, depth=1, heads=2)
    assert model(torch.randn(2, 3, 8)).shape == (2, 3, 8)
    with pytest.raises(ValueError, match="embeddings"):
        model(torch.randn(2, 3, 7))
    lm = Transformer(vocab_size=10, width=8, depth=1, heads=2)
    with pytest.raises(ValueError, match="token ids must lie"):
        lm(torch.tensor([[3, 10]]))
    with pytest.raises(ValueError, match="non-decreasing"):
        lm(torch.tensor([[1, 2]]), steps=torch.tensor([1, 0]))


def test_padding_outputs_zero_and_ignored():
    torch.manual_seed(0)
    model = Transformer(vocab_size=30, width=16, depth=2, heads=2)
    ids = torch.randint(0, 30, (1, 5))
    mask = torch.tensor([[True, True, False, True, True]])
    out = model(ids, mask=mask)
    alone = model(ids[:, [0, 1, 3, 4]])
    assert torch.allclose(out[0, [0, 1, 3, 4]], alone[0], atol=1e-5)
    assert torch.equal(out[0, 2], torch.zeros(16))
