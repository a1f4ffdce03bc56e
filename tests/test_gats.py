import pytest
import torch
import torch.nn.functional as F
from helpers import randomize_scatter

from gats_mm import GATSLayer, Modality
from gats_mm.core.gats import CPU_PAD_MIN_QUERIES, RECENCY_GRID_RMS, attention, query_units, recency_init
from gats_mm.core.reference import dense_gats_layer
from gats_mm.core.transformer import patch_positions

# Figure 2 (bottom) of the paper, in our terms: three modalities, every N_m = 2, arrivals
# interleaved over steps 0..7 (a at 0, b at 1, a at 2, c at 3, b at 4, a at 5, a and b at 6, c at 7).
FIGURE2_STEPS = {"a": torch.tensor([0, 2, 5, 6]), "b": torch.tensor([1, 4, 6]), "c": torch.tensor([3, 7])}
# For each query token: the gathered tokens of each stream, most recent first, -1 = empty slot.
FIGURE2_EXPECTED = {
    "a": [
        {"a": [0, -1], "b": [-1, -1], "c": [-1, -1]},  # a0 @0: only itself
        {"a": [1, 0], "b": [0, -1], "c": [-1, -1]},  # a1 @2
        {"a": [2, 1], "b": [1, 0], "c": [0, -1]},  # a2 @5: a0 has dropped out of a's window
        {"a": [3, 2], "b": [2, 1], "c": [0, -1]},  # a3 @6 sees b2 of the same step
    ],
    "b": [
        {"a": [0, -1], "b": [0, -1], "c": [-1, -1]},  # b0 @1
        {"a": [1, 0], "b": [1, 0], "c": [0, -1]},  # b1 @4
        {"a": [3, 2], "b": [2, 1], "c": [0, -1]},  # b2 @6 sees a3 of the same step
    ],
    "c": [
        {"a": [1, 0], "b": [0, -1], "c": [0, -1]},  # c0 @3
        {"a": [3, 2], "b": [2, 1], "c": [1, 0]},  # c1 @7
    ],
}


def figure2_layer(steered=True):
    torch.manual_seed(0)
    layer = GATSLayer(
        [Modality(n, width=w, context=2, steered=steered) for n, w in zip("abc", (8, 12, 6), strict=True)], 8, 2, 16
    )
    randomize_scatter(layer)
    return layer


def figure2_inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        n: torch.randn(1, len(s), w, generator=g) for (n, s), w in zip(FIGURE2_STEPS.items(), (8, 12, 6), strict=True)
    }


def test_gather_hand_worked_figure2():
    gathered = figure2_layer().gathered(FIGURE2_STEPS)
    for query, rows in FIGURE2_EXPECTED.items():
        for i, expected in enumerate(rows):
            for source, idx in expected.items():
                assert gathered[query][source][0, i].tolist() == idx, (query, i, source)


def test_gather_perturbation_outside_window_has_no_effect_inside_does():
    layer = figure2_layer()
    xs = figure2_inputs()
    base = layer(xs, FIGURE2_STEPS)
    query = ("a", 2)  # a2 @ step 5; its G is a1, a2, b0, b1, c0
    outside = [("a", 0), ("a", 3), ("b", 2), ("c", 1)]  # too old, or later steps
    inside = [("a", 1), ("b", 0), ("b", 1), ("c", 0)]
    for stream, i in outside + inside:
        changed = {k: v.clone() for k, v in xs.items()}
        changed[stream][0, i] += 1.0
        out = layer(changed, FIGURE2_STEPS)[query[0]][0, query[1]]
        if (stream, i) in outside:
            assert torch.equal(out, base[query[0]][0, query[1]]), (stream, i)
        else:
            assert not torch.allclose(out, base[query[0]][0, query[1]]), (stream, i)


def test_gather_never_sees_later_steps():
    layer = figure2_layer()
    xs = figure2_inputs()
    base = layer(xs, FIGURE2_STEPS)
    for cut in range(8):  # change every token after step `cut`; nothing at or before it moves
        changed = {n: torch.where((s > cut)[None, :, None], xs[n] + 3.0, xs[n]) for n, s in FIGURE2_STEPS.items()}
        out = layer(changed, FIGURE2_STEPS)
        for n, s in FIGURE2_STEPS.items():
            assert torch.equal(out[n][0, s <= cut], base[n][0, s <= cut]), (cut, n)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("contexts", [(3, 5, 2), (9, 20, 6), (3, 14, 2)], ids=["built", "factored", "mixed"])
def test_gather_matches_dense_reference(seed, contexts):
    """Windows shorter than their streams are built; streams no longer than a window are
    attended factored (:class:`gats_mm.core.gats.Window`)."""
    g = torch.Generator().manual_seed(seed)
    mods = [
        Modality("a", 8, contexts[0], steered=False),
        Modality("b", 12, contexts[1]),
        Modality("c", 16, contexts[2]),
    ]
    layer = GATSLayer(mods, 16, 4, 32)
    randomize_scatter(layer)
    lengths = {"a": 9, "b": 14, "c": 6}
    steps = {n: torch.sort(torch.randint(0, 8, (2, t), generator=g), dim=1).values for n, t in lengths.items()}
    xs = {m.name: torch.randn(2, lengths[m.name], m.width, generator=g) for m in mods}
    mask = {n: torch.rand(2, t, generator=g) > 0.2 for n, t in lengths.items()}
    drop = {"a": torch.tensor([False, True])}
    fast = layer(xs, steps, mask, drop)
    dense = dense_gats_layer(layer, xs, steps, mask, drop)
    for n in xs:
        assert (fast[n] - dense[n]).abs().max() <= 1e-5, n


@pytest.mark.parametrize("image_first", [True, False])
@pytest.mark.parametrize("text_context", [4, 8])
def test_shared_and_unseen_windows_match_dense_reference(image_first, text_context):
    """The two passes of the bimodal model: an image at one step and a caption one token a step.
    Image first: every caption token gathers the same image window (built once, shared by the
    units); caption first: no caption token can see the image (the source is left out). A
    caption no longer than its context is attended factored."""
    g = torch.Generator().manual_seed(0)
    layer = GATSLayer([Modality("text", 12, text_context), Modality("image", 8, 6)], 16, 4, 32)
    randomize_scatter(layer)
    length = 5
    text_steps = torch.arange(1, length + 1) if image_first else torch.arange(length)
    steps = {"text": text_steps, "image": torch.full((6,), 0 if image_first else length)}
    xs = {"text": torch.randn(2, length, 12, generator=g), "image": torch.randn(2, 6, 8, generator=g)}
    mask = {"text": torch.tensor([[True] * length, [True] * (length - 2) + [False] * 2])}
    fast, dense = layer(xs, steps, mask), dense_gats_layer(layer, xs, steps, mask)
    for n in xs:
        assert (fast[n] - dense[n]).abs().max() <= 1e-5, n


@pytest.mark.parametrize("length", [3, 6, 9])
def test_one_step_of_unpadded_queries_matches_dense_reference(length):
    """A frame's codes (one step, no padding) take the window of their stream's newest tokens
    without a search (:meth:`gats_mm.core.gats.Window.newest`): shorter than, as long as and longer
    than the window of 6, after another stream's tokens."""
    g = torch.Generator().manual_seed(length)
    layer = GATSLayer([Modality("text", 12, 4), Modality("image", 8, 6)], 16, 4, 32)
    randomize_scatter(layer)
    steps = {"text": torch.arange(4), "image": torch.full((length,), 4)}
    xs = {"text": torch.randn(2, 4, 12, generator=g), "image": torch.randn(2, length, 8, generator=g)}
    fast, dense = layer(xs, steps), dense_gats_layer(layer, xs, steps)
    for n in xs:
        assert (fast[n] - dense[n]).abs().max() <= 1e-5, n


@pytest.mark.parametrize("length", [3, 6, 9])
def test_one_step_of_several_steered_streams_is_one_pass_of_the_block(length, monkeypatch):
    """A frame and its step's action tokens, both steered, gather one set: one pass of the block
    updates both (:meth:`GATSLayer._steer_step`), as the dense reference does and, gradients
    included, as steering each stream apart does. A frame longer than its window of 6 (9) leaves
    queries outside it: each stream is then steered apart."""
    g = torch.Generator().manual_seed(length)
    modalities = [Modality("text", 12, 4, steered=False), Modality("image", 8, 6), Modality("action", 8, 3)]
    layer = GATSLayer(modalities, 16, 4, 32)
    randomize_scatter(layer)
    steps = {"text": torch.arange(4), "image": torch.full((length,), 4), "action": torch.full((2,), 4)}
    xs = {
        "text": torch.randn(2, 4, 12, generator=g),
        "image": torch.randn(2, length, 8, generator=g),
        "action": torch.randn(2, 2, 8, generator=g),
    }
    dense = dense_gats_layer(layer, xs, steps)

    def run(refused: str) -> tuple[dict, list]:
        layer.zero_grad()
        with monkeypatch.context() as m:
            m.setattr(layer, refused, lambda *args: pytest.fail(f"{refused} ran"))
            out = layer(xs, steps)
        sum(o.square().sum() for o in out.values()).backward()
        return out, [p.grad.clone() for p in layer.parameters() if p.grad is not None]

    if length > 6:
        apart, _ = run("_steer_step")
        for n in xs:
            assert (apart[n] - dense[n]).abs().max() <= 1e-5, n
        return
    together, grads = run("_steer")
    for n in xs:
        assert (together[n] - dense[n]).abs().max() <= 1e-5, n
    monkeypatch.setattr(layer, "_one_step", lambda *args: False)
    apart, apart_grads = run("_steer_step")
    for n in xs:
        assert (together[n] - apart[n]).abs().max() <= 1e-6, n
    assert len(grads) == len(apart_grads) > 0
    assert all((a - b).abs().max() <= 1e-5 for a, b in zip(grads, apart_grads, strict=True))


def test_query_outside_its_own_window_is_unaltered():
    # Five tokens of b share one step but b's window holds 2: the first three are not in G.
    layer = GATSLayer([Modality("a", 8, 2), Modality("b", 8, 2)], 8, 2, 16)
    randomize_scatter(layer)
    xs = {"a": torch.randn(1, 2, 8), "b": torch.randn(1, 5, 8)}
    steps = {"a": torch.tensor([0, 1]), "b": torch.tensor([1, 1, 1, 1, 1])}
    out = layer(xs, steps)
    assert torch.equal(out["b"][0, :3], xs["b"][0, :3])
    assert not torch.allclose(out["b"][0, 3:], xs["b"][0, 3:])


def test_gate_is_a_scalar_in_unit_interval_and_identity_gate_starts_nearly_closed():
    layer = GATSLayer([Modality("t", 8, 1, identity=True), Modality("v", 12, 4, steered=False)], 8, 2, 16)
    assert layer.gate["t"].out_features == 1
    assert torch.sigmoid(layer.gate["t"].bias).item() < 0.01
    assert isinstance(layer.proj["t"], torch.nn.Identity) and isinstance(layer.readout["t"], torch.nn.Identity)
    with pytest.raises(ValueError, match="identity"):
        GATSLayer([Modality("t", 12, 1, identity=True)], 8, 2, 16)


def test_query_units_group_same_step_queries_and_stay_small():
    # One sample: 6 one-token steps then a 12-token image at one step; R = 7 runs, L = ceil(18 / 7) = 3.
    steps = torch.tensor([[0, 1, 2, 3, 4, 5] + [6] * 12])
    unit, place, unit_steps, length = query_units(steps)
    assert length == 3
    assert unit[0].tolist() == [0, 1, 2, 3, 4, 5, 6, 6, 6, 7, 7, 7, 8, 8, 8, 9, 9, 9]
    assert place[0].tolist() == [0] * 6 + [0, 1, 2] * 4
    assert unit_steps[0].tolist() == [0, 1, 2, 3, 4, 5, 6, 6, 6, 6]
    # Every (unit, place) pair is used once: no two queries collide.
    assert len(set(zip(unit[0].tolist(), place[0].tolist(), strict=True))) == 18


def test_a_grid_stream_starts_each_recency_slot_at_the_position_of_the_patch_it_gathers():
    """Modality(grid=G): a query after a frame gathers its patches most recent first, and slot
    j's starting embedding is the 2-D position of the patch found there, for every frame."""
    grid, frames = 3, 2
    image = Modality("image", width=8, context=grid * grid, grid=grid)
    layer = GATSLayer([image, Modality("text", width=8, context=4)], 16, 2, 32)
    steps = torch.arange(frames).repeat_interleave(grid * grid)
    gathered = layer.gathered({"image": steps, "text": torch.arange(frames)})["text"]["image"][0]
    table = patch_positions(grid, 16, RECENCY_GRID_RMS)
    for t in range(frames):
        patches = gathered[t] - t * grid * grid  # the gathered patches' raster indices in frame t
        assert patches.tolist() == list(range(grid * grid - 1, -1, -1))
        assert torch.equal(layer.recency["image"], table[patches])
    assert layer.recency["image"].pow(2).mean().sqrt().item() == pytest.approx(RECENCY_GRID_RMS, rel=1e-5)
    assert layer.recency["text"].std().item() == pytest.approx(0.02, rel=0.5)  # no grid: N(0, 0.02)
    wider = Modality("image", width=8, context=2 * grid * grid, grid=grid)  # two frames' worth of slots
    assert torch.equal(recency_init(wider, 16), table[list(range(grid * grid - 1, -1, -1)) * 2])
    with pytest.raises(ValueError, match="divisible by 4"):
        recency_init(image, 6)
    with pytest.raises(ValueError, match="grid"):
        Modality("image", width=8, context=4, grid=0)


@pytest.mark.parametrize("channels", [4, 8, 16])
@pytest.mark.parametrize("masked", [True, False])
def test_attention_pads_narrow_heads_without_changing_the_result(channels, masked):
    """Zero channels added to queries, keys and values change neither the output nor the gradients
    (enough queries that narrow heads are padded)."""
    g = torch.Generator().manual_seed(0)
    queries = CPU_PAD_MIN_QUERIES
    q, k, v = (torch.randn(2, 3, n, channels, generator=g).requires_grad_() for n in (queries, 7, 7))
    allowed = torch.rand(2, 1, 1, 7, generator=g) > 0.3 if masked else None
    grad = torch.randn(2, 3, queries, channels, generator=g)
    results = []
    for fn in (attention, lambda q, k, v, a: F.scaled_dot_product_attention(q, k, v, attn_mask=a)):
        out = fn(q, k, v, allowed)
        results.append((out, *torch.autograd.grad(out, (q, k, v), grad)))
    for ours, theirs in zip(*results, strict=True):
        torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-5)
