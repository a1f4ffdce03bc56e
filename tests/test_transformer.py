import pytest
import torch

from gats_mm import Transformer
from gats_mm.core.streams import StreamLayout
from gats_mm.core.transformer import patch_positions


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


def test_patch_positions_place_tokens_inside_their_step():
    """Rotary attention cannot tell apart the tokens of a step whose inputs are all alike (a fully
    masked image); 2-D patch positions can, and they restart at every step (every frame)."""
    torch.manual_seed(0)
    ids = torch.full((1, 8), 3)
    steps = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1])  # two frames of four patches
    plain = Transformer(vocab_size=5, width=16, depth=2, heads=2)
    h = plain(ids, steps=torch.zeros(8, dtype=torch.long))
    torch.testing.assert_close(h, h[:, :1].expand_as(h))
    patched = Transformer(vocab_size=5, width=16, depth=2, heads=2, patch_grid=2)
    h = patched(ids, steps=steps)
    assert not torch.allclose(h[0, 0], h[0, 1])
    assert torch.equal(
        patched.embed(ids, StreamLayout.build(1, 8, steps)), patched.tokens(ids) + patched.patches.repeat(2, 1)
    )
    with pytest.raises(ValueError, match="at most 4 tokens"):
        patched(torch.full((1, 5), 3), steps=torch.zeros(5, dtype=torch.long))
    with pytest.raises(ValueError, match="needs the stream layout"):
        patched.embed(ids)


def test_index_in_step_skips_padding_and_continues_a_stream():
    steps = torch.tensor([[0, 0, 0, 1, 1, 2, 2], [0, 0, 1, 1, 1, 1, 2]])
    valid = torch.tensor([[1, 1, 1, 1, 1, 1, 0], [0, 1, 1, 1, 0, 1, 1]]).bool()
    layout = StreamLayout.build(2, 7, steps, valid)
    assert layout.index_in_step().tolist() == [[0, 1, 2, 0, 1, 0, 0], [0, 0, 0, 1, 0, 2, 0]]
    later = StreamLayout.build(2, 3, torch.tensor([5, 5, 5]), after=layout.tail())
    assert later.index_in_step().tolist() == [[0, 1, 2], [0, 1, 2]]


def test_patch_positions_tell_rows_and_columns_apart():
    """Row and column each own half the channels: two patches of one column share the column
    half, two of one row the row half; the table is fixed and saved with no weights."""
    table = patch_positions(3, 8)
    assert table.shape == (9, 8)
    same_column, same_row = (0, 3), (0, 1)  # raster order: (0,0), (1,0) and (0,1)
    assert torch.equal(table[same_column[0], 4:], table[same_column[1], 4:])
    assert not torch.equal(table[same_column[0], :4], table[same_column[1], :4])
    assert torch.equal(table[same_row[0], :4], table[same_row[1], :4])
    assert len({tuple(r.tolist()) for r in table}) == 9
    assert "patches" not in Transformer(vocab_size=5, width=8, depth=1, heads=2, patch_grid=3).state_dict()
