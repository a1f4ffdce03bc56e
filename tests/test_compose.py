import random

import pytest
import torch
from helpers import agent_episode, randomize_scatter, three_streams

from gats_mm import GATS, Composite, Modality, Transformer, placement
from gats_mm.core.compose import GATHERED, needed
from gats_mm.core.streams import StreamLayout


def test_placement_paper_formula():
    assert placement(4, 12, "paper") == [3, 6, 9, 11]
    assert placement(4, 12) == [3, 6, 9, 11]


def test_placement_even_reproduces_figure5():
    # Language 6, video 4, action 2 blocks, one GATS layer: after blocks 3, 2 and 1.
    assert [placement(1, L, "even") for L in (6, 4, 2)] == [[3], [2], [1]]


def test_placement_single_block_is_zero():
    assert placement(3, 1, "paper") == [0, 0, 0]
    assert placement(2, 1, "even") == [0, 0]


def test_placement_collisions_run_in_order():
    assert placement(4, 2) == [1, 1, 1, 1]
    # Two GATS layers after the same block run in order k, the second on the first one's update.
    torch.manual_seed(0)
    comp = Transformer(vocab_size=20, width=8, depth=2, heads=2)
    gats = GATS([Modality("x", 8, 3)], depth=2, width=8, heads=2)
    randomize_scatter(gats)
    model = Composite({"x": comp}, gats, placement={"x": [1, 1]})
    ids = torch.randint(0, 20, (1, 4))
    layout = StreamLayout.build(1, 4)
    ctx = comp.attention_context(layout, layout)

    def by_hand(order):
        h, _ = comp.blocks[0](comp.embed(ids), ctx)
        for k in order:
            h = gats.layers[k]({"x": h})["x"]
        return comp.norm(comp.blocks[1](h, ctx)[0])

    out = model({"x": ids})["x"]
    assert torch.allclose(out, by_hand([0, 1]), atol=1e-6)
    assert not torch.allclose(out, by_hand([1, 0]), atol=1e-3)
    with pytest.raises(ValueError, match="mode"):
        placement(2, 4, "proportional")


def test_identity_at_init():
    torch.manual_seed(0)
    lm = Transformer(vocab_size=50, width=32, depth=3, heads=4)
    vit = Transformer(vocab_size=40, width=24, depth=4, heads=2, context=2)
    act = Transformer(vocab_size=None, width=16, depth=2, heads=2, context=3)
    gats = GATS(
        [Modality("text", 32, 4), Modality("image", 24, 6), Modality("action", 16, 3)], depth=3, width=16, heads=2
    )
    model = Composite({"text": lm, "image": vit, "action": act}, gats)
    inputs, steps = agent_episode(batch=2, env_steps=3)
    out = model(inputs, steps)
    for name, comp in model.components.items():
        assert torch.equal(out[name], comp(inputs[name], steps[name])), name


def test_unsteered_stream_equals_component_alone_with_random_gats():
    model, comps = three_streams(steered=(False, True, True))
    inputs, steps = agent_episode(batch=2, env_steps=3)
    out = model(inputs, steps)
    assert torch.equal(out["text"], comps["text"](inputs["text"], steps["text"]))
    assert not torch.allclose(out["image"], comps["image"](inputs["image"], steps["image"]))
    for layer in model.gats.layers:
        assert "text" not in layer.readout and "text" not in layer.gate and "text" not in layer.gate_norm
        assert not any(
            n.startswith(("readout.text", "gate.text", "gate_norm.text")) for n, _ in layer.named_parameters()
        )


def test_variable_widths():
    model, _ = three_streams()
    inputs, steps = agent_episode(batch=2, env_steps=3)
    out = model(inputs, steps)
    assert {n: tuple(o.shape) for n, o in out.items()} == {
        "text": (2, 5, 32),
        "image": (2, 12, 24),
        "action": (2, 6, 16),
    }
    with pytest.raises(ValueError, match="width"):
        Composite({"x": Transformer(10, 8, 1, 2)}, GATS([Modality("x", 16, 2)], 1, 8, 2))


def test_flamingo_case_section_2_4():
    # Vision run first (V features at step 0), then the LM; text context 1, image context V,
    # only text steered, p_text and r_text identities (d == text width).
    torch.manual_seed(0)
    v = 6
    lm = Transformer(vocab_size=50, width=16, depth=2, heads=2)
    vit = Transformer(vocab_size=None, width=24, depth=1, heads=2)
    gats = GATS([Modality("text", 16, 1, identity=True), Modality("image", 24, v, steered=False)], 2, 16, 2)
    model = Composite({"text": lm, "image": vit}, gats)
    layer = gats.layers[0]
    assert isinstance(layer.proj["text"], torch.nn.Identity) and "image" not in layer.readout
    ids, image = torch.randint(0, 50, (1, 5)), torch.randn(1, v, 24)
    steps = {"text": torch.arange(1, 6), "image": torch.zeros(v, dtype=torch.long)}
    gathered = layer.gathered(steps)["text"]
    assert (gathered["text"][0, :, 0] == torch.arange(5)).all() and gathered["text"].shape[-1] == 1
    assert (gathered["image"][0] == torch.arange(v - 1, -1, -1)).all()  # every caption token sees all V
    out = model({"text": ids, "image": image}, steps)
    assert torch.equal(out["image"], vit(image, steps["image"]))
    alone = lm(ids, steps["text"])
    closed = (out["text"] - alone).abs().max()
    with torch.no_grad():
        for layer in gats.layers:
            layer.gate["text"].bias.fill_(4.0)
    opened = (model({"text": ids, "image": image}, steps)["text"] - alone).abs().max()
    assert 0 < closed < 0.2 * opened  # the nearly closed gate starts close to the LM alone


def _random_episode(seed):
    """Random contexts, interleaved steps at different rates, and a feeding plan."""
    rnd = random.Random(seed)
    contexts = tuple(rnd.choice([None, 1, 2, 3]) for _ in range(3))
    contexts = (contexts[0], contexts[1] or 2, contexts[2] or 1)  # vision and action bounded
    gats_contexts = tuple(rnd.randint(1, 7) for _ in range(3))
    model, _ = three_streams(contexts, gats_contexts, steered=(rnd.random() < 0.5, True, True), seed=seed)
    g = torch.Generator().manual_seed(seed)
    text_len, env_steps = rnd.randint(1, 4), rnd.randint(3, 6)
    image_steps, action_steps = [], []
    for t in range(text_len, text_len + env_steps):
        if rnd.random() < 0.7:  # frames arrive at a lower rate than actions
            image_steps += [t] * 3
        action_steps += [t] * rnd.randint(1, 2)
    steps = {"text": torch.arange(text_len), "image": torch.tensor(image_steps, dtype=torch.long)}
    steps["action"] = torch.tensor(action_steps, dtype=torch.long)
    inputs = {
        "text": torch.randint(0, 50, (2, text_len), generator=g),
        "image": torch.randint(0, 40, (2, len(image_steps)), generator=g),
        "action": torch.randn(2, len(action_steps), 16, generator=g),
    }
    return model, inputs, steps


@pytest.mark.parametrize("seed", range(6))
def test_streaming_equals_parallel(seed):
    model, inputs, steps = _random_episode(seed)
    parallel = model(inputs, steps)
    session = model.session(batch_size=2)
    pieces = {n: [] for n in inputs}
    # The instruction in one multi-step chunk, then one call per step.
    out = session.step({"text": inputs["text"]}, steps={"text": steps["text"]})
    pieces["text"].append(out["text"])
    for t in sorted(set(torch.cat([steps["image"], steps["action"]]).tolist())):
        fed = {n: inputs[n][:, steps[n] == t] for n in ("image", "action") if (steps[n] == t).any()}
        for n, o in session.step(fed, step=t).items():
            pieces[n].append(o)
    for n in inputs:
        streamed = torch.cat(pieces[n], dim=1)
        assert (streamed - parallel[n]).abs().max() <= 1e-5, n


@pytest.mark.parametrize("seed", range(3))
def test_outputs_skip_what_feeds_nothing_and_change_nothing_else(seed):
    model, inputs, steps = _random_episode(seed)
    full = model(inputs, steps)
    only = model(inputs, steps, outputs=("action",))
    assert set(only) == {"action"} and torch.equal(only["action"], full["action"])
    session = model.session(batch_size=2, outputs=("action",))
    assert session.step({"text": inputs["text"]}, steps={"text": steps["text"]}) == {}
    pieces = []
    for t in sorted(set(torch.cat([steps["image"], steps["action"]]).tolist())):
        fed = {n: inputs[n][:, steps[n] == t] for n in ("image", "action") if (steps[n] == t).any()}
        pieces += [o for n, o in session.step(fed, step=t).items() if n == "action"]
    assert (torch.cat(pieces, dim=1) - full["action"]).abs().max() <= 1e-5
    assert len(session.kv["image"]) == model.positions["image"][-1]  # the blocks above were never run


def test_streaming_with_padding_equals_parallel():
    model, _ = three_streams(contexts=(None, 2, 2))
    inputs, steps = agent_episode(batch=2, env_steps=4, text_len=4)
    mask = {n: torch.ones_like(s, dtype=torch.bool).expand(2, -1).clone() for n, s in steps.items()}
    mask["text"][1, 3] = False  # a shorter instruction for sample 1
    mask["action"][0, 2:4] = False  # no action tokens for sample 0 at the second step
    parallel = model(inputs, steps, mask)
    session = model.session(batch_size=2)
    pieces = {n: [] for n in inputs}
    pieces["text"].append(
        session.step({"text": inputs["text"]}, steps={"text": steps["text"]}, mask={"text": mask["text"]})["text"]
    )
    for t in range(4, 8):
        cols = {n: steps[n] == t for n in ("image", "action")}
        out = session.step(
            {n: inputs[n][:, c] for n, c in cols.items()}, step=t, mask={n: mask[n][:, c] for n, c in cols.items()}
        )
        for n, o in out.items():
            pieces[n].append(o)
    for n in inputs:
        assert (torch.cat(pieces[n], 1) - parallel[n]).abs().max() <= 1e-5, n


def test_session_evaluates_a_step_without_committing():
    model, _ = three_streams()
    inputs, steps = agent_episode(batch=1, env_steps=2)
    session = model.session(batch_size=1)
    session.step({"text": inputs["text"]}, steps={"text": steps["text"]})
    frame = {"image": inputs["image"][:, :4], "action": inputs["action"][:, :2]}
    tries = [session.step({"image": torch.randint(0, 40, (1, 4)), "action": frame["action"]}, step=5, commit=False)]
    first = session.step(frame, step=5, commit=False)
    assert torch.equal(session.step(frame, step=5, commit=False)["image"], first["image"])
    assert not torch.allclose(tries[0]["image"], first["image"])
    session.step(frame, step=5)
    second = session.step({"image": inputs["image"][:, 4:], "action": inputs["action"][:, 2:]}, step=6)
    parallel = model(inputs, steps)
    assert (second["image"] - parallel["image"][:, 4:]).abs().max() <= 1e-5
    with pytest.raises(ValueError, match="after the last committed step"):
        session.step(frame, step=6)


def test_session_caches_are_bounded():
    model, _ = three_streams(contexts=(None, 2, 3), gats_contexts=(4, 6, 3))
    session = model.session(batch_size=1)
    session.step({"text": torch.randint(0, 50, (1, 5))}, steps={"text": torch.arange(5)})
    sizes = []
    for t in range(5, 45):
        session.step({"image": torch.randint(0, 40, (1, 4)), "action": torch.randn(1, 2, 16)}, step=t)
        sizes.append(session.cache_size())
    # A query at step t sees its own step and the previous context - 1: that is what stays cached.
    assert sizes[-1] == sizes[10] == {"text": 5, "image": (2 - 1) * 4, "action": (3 - 1) * 2}
    for layer_memory in session.memory:
        assert {n: m.kv.shape[1] for n, m in layer_memory.items()} == {"text": 4, "image": 6, "action": 3}


def test_a_session_builds_the_window_of_a_stream_it_no_longer_feeds_once():
    model, _ = three_streams(gats_contexts=(4, 6, 3))
    session = model.session(batch_size=1)
    session.step({"text": torch.randint(0, 50, (1, 5))}, steps={"text": torch.arange(5)})
    windows = []
    for t in range(5, 9):
        session.step({"image": torch.randint(0, 40, (1, 4)), "action": torch.randn(1, 2, 16)}, step=t)
        windows.append([layer["text"].built[4, 2] for layer in session.memory])  # text context 4, 2 heads
    assert all(w is first for later in windows for w, first in zip(later, windows[0], strict=True))


@pytest.mark.parametrize("side", ["right", "left"])
def test_batch_invariance(side):
    model, _ = three_streams()
    a_inputs, a_steps = agent_episode(batch=1, env_steps=2, text_len=3, seed=1)
    b_inputs, b_steps = agent_episode(batch=1, env_steps=4, text_len=5, seed=2)
    alone = model(a_inputs, a_steps)
    batch, steps, mask = {}, {}, {}
    for n in a_inputs:
        pad = b_inputs[n].shape[1] - a_inputs[n].shape[1]
        filler = torch.zeros_like(b_inputs[n][:, :pad])
        parts = [a_inputs[n], filler] if side == "right" else [filler, a_inputs[n]]
        batch[n] = torch.cat([torch.cat(parts, 1), b_inputs[n]])
        garbage = torch.full((pad,), 99)  # steps of padded tokens are ignored
        s = [a_steps[n], garbage] if side == "right" else [torch.zeros(pad, dtype=torch.long), a_steps[n]]
        steps[n] = torch.stack([torch.cat(s), b_steps[n]])
        m = [torch.ones(a_steps[n].shape[0]), torch.zeros(pad)]
        mask[n] = torch.stack([torch.cat(m if side == "right" else m[::-1]), torch.ones(b_steps[n].shape[0])]).bool()
    out = model(batch, steps, mask)
    for n in a_inputs:
        assert (out[n][0][mask[n][0]] - alone[n][0]).abs().max() <= 1e-5, n
        assert torch.equal(out[n][0][~mask[n][0]], torch.zeros_like(out[n][0][~mask[n][0]]))


def test_frozen_components_get_no_gradients_and_every_gats_parameter_does():
    torch.manual_seed(0)
    comps = {
        "text": Transformer(vocab_size=50, width=32, depth=3, heads=4),
        "image": Transformer(vocab_size=40, width=24, depth=2, heads=2, context=2),
        "action": Transformer(vocab_size=None, width=16, depth=2, heads=2, context=3),
    }
    gats = GATS([Modality("text", 32, 4, steered=False), Modality("image", 24, 4), Modality("action", 16, 2)], 2, 16, 2)
    randomize_scatter(gats, std=0.1)
    model = Composite(comps, gats, frozen=("text", "image", "action"))
    inputs, steps = agent_episode(batch=2, env_steps=3)
    out = model(inputs, steps)
    (out["image"].pow(2).mean() + out["action"].pow(2).mean()).backward()
    for name, comp in comps.items():
        assert all(not p.requires_grad and p.grad is None for p in comp.parameters()), name
    for name, p in gats.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_per_sample_drop_equals_running_without_that_modality():
    model, _ = three_streams(steered=(True, True, True))
    inputs, steps = agent_episode(batch=2, env_steps=3)
    out = model(inputs, steps, drop={"text": torch.tensor([False, True])})
    without = model({n: inputs[n][1:] for n in ("image", "action")}, {n: steps[n] for n in ("image", "action")})
    for n in ("image", "action"):
        assert (out[n][1] - without[n][0]).abs().max() <= 1e-5, n
    text_alone = model.components["text"](inputs["text"][1:], steps["text"])[0]
    assert (out["text"][1] - text_alone).abs().max() <= 1e-5  # a dropped stream is left unaltered
    with_text = model({n: x[:1] for n, x in inputs.items()}, steps)
    for n in inputs:
        assert (out[n][0] - with_text[n][0]).abs().max() <= 1e-5, n
    session = model.session(batch_size=2, drop={"text": torch.tensor([False, True])})
    session.step({"text": inputs["text"]}, steps={"text": steps["text"]})
    streamed = session.step({"image": inputs["image"][:, :4], "action": inputs["action"][:, :2]}, step=5)
    assert (streamed["image"] - out["image"][:, :4]).abs().max() <= 1e-5


def test_a_session_of_copies_equals_running_every_row():
    """Classifier-free guidance's batch: two copies, the second with the text dropped. With
    ``copies=2`` the blocks below GATS run on one copy, cached keys included (image context 2)."""
    model, _ = three_streams(steered=(True, True, True))
    inputs, steps = agent_episode(batch=2, env_steps=4)
    inputs = {n: x.repeat(2, *[1] * (x.dim() - 1)) for n, x in inputs.items()}
    drop = {"text": torch.tensor([False, False, True, True])}
    embedded = []
    model.components["image"].embed = lambda x, layout, embed=model.components["image"].embed: (
        embedded.append(x.shape[0]) or embed(x, layout)
    )
    outputs = []
    for copies in (1, 2):
        session = model.session(batch_size=4, drop=drop, copies=copies)
        text = session.step({"text": inputs["text"]}, steps={"text": steps["text"]})["text"]
        pieces = {"text": [text], "image": [], "action": []}
        for t in range(5, 9):
            for n, o in session.step({n: inputs[n][:, steps[n] == t] for n in ("image", "action")}, step=t).items():
                pieces[n].append(o)
        outputs.append({n: torch.cat(p, dim=1) for n, p in pieces.items()})
        assert not torch.equal(outputs[-1]["image"][:2], outputs[-1]["image"][2:])  # the drop tells them apart
    for n in inputs:
        assert (outputs[0][n] - outputs[1][n]).abs().max() <= 1e-5, n
    assert embedded == [4] * 4 + [2] * 4  # one frame per step: every row, then one copy
    with pytest.raises(ValueError, match="the inputs differ"):
        session.step({"image": torch.arange(4)[:, None] % 40}, step=9)
    with pytest.raises(ValueError, match="divide the batch size"):
        model.session(batch_size=3, copies=2)


def test_a_session_takes_the_lower_blocks_of_a_frame_another_session_ran():
    """An agent's perception and policy see the same frame: with a vision context of one frame,
    the policy's session takes the frame below GATS from the session that evaluated it (at
    another step, uncommitted) and gives the parallel forward's outputs without embedding it."""
    model, _ = three_streams(contexts=(None, 1, 3), steered=(True, True, True))
    inputs, steps = agent_episode(batch=2, env_steps=4)
    looker, session = model.session(batch_size=2), model.session(batch_size=2)
    for s in (looker, session):
        s.step({"text": inputs["text"]}, steps={"text": steps["text"]})
    embedded = []
    model.components["image"].embed = lambda x, layout, embed=model.components["image"].embed: (
        embedded.append(x.shape[0]) or embed(x, layout)
    )
    pieces = {"image": [], "action": []}
    for t in range(5, 9):
        frame = {n: inputs[n][:, steps[n] == t] for n in ("image", "action")}
        looker.step(frame, step=5, commit=False)
        below = {"image": looker.below["image"]}
        for n, o in session.step(frame, step=t, below=below).items():
            pieces[n].append(o)
        assert session.below["image"] is below["image"]
    assert embedded == [2] * 4  # the looker's frames only
    parallel = model(inputs, steps)
    for n, p in pieces.items():
        assert (torch.cat(p, dim=1) - parallel[n]).abs().max() <= 1e-5, n
    with pytest.raises(ValueError, match="first copy of the tokens"):
        session.step({"image": inputs["image"][:, :4]}, step=9, below={"image": looker.below["action"]})


def test_composite_input_errors():
    model, _ = three_streams()
    inputs, _ = agent_episode(batch=2, env_steps=2)
    with pytest.raises(ValueError, match="no component"):
        model({"audio": inputs["text"]})
    with pytest.raises(ValueError, match="same batch size"):
        model({"text": inputs["text"], "image": inputs["image"][:1]})
    with pytest.raises(ValueError, match="components"):
        Composite({"text": Transformer(10, 32, 1, 2)}, model.gats)
    session = model.session(batch_size=2)
    with pytest.raises(ValueError, match="exactly one"):
        session.step({"text": inputs["text"]})


def test_gathered_activations_are_what_the_last_gats_layer_reads():
    model, inputs, steps = _random_episode(0)
    out = model(inputs, steps, outputs=("action",), gathered=("image",))
    assert set(out) == {"action", "image" + GATHERED}
    assert torch.equal(out["action"], model(inputs, steps, outputs=("action",))["action"])
    image = out["image" + GATHERED]
    assert image.shape == (*inputs["image"].shape, 24)
    image.square().sum().backward()
    first, last = model.gats.layers  # the first layer's steering is in them, the last layer's not
    assert first.readout["image"].weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in last.parameters())


@pytest.mark.parametrize("seed", range(3))
def test_a_session_returns_the_gathered_activations_of_the_parallel_forward(seed):
    model, inputs, steps = _random_episode(seed)
    parallel = model(inputs, steps, outputs=(), gathered=("image",))
    assert set(parallel) == {"image" + GATHERED}
    session = model.session(batch_size=2, outputs=(), gathered=("image",))
    assert session.step({"text": inputs["text"]}, steps={"text": steps["text"]}) == {}  # no image fed
    pieces = []
    for t in sorted(set(torch.cat([steps["image"], steps["action"]]).tolist())):
        fed = {n: inputs[n][:, steps[n] == t] for n in ("image", "action") if (steps[n] == t).any()}
        pieces += list(session.step(fed, step=t).values())
    assert (torch.cat(pieces, dim=1) - parallel["image" + GATHERED]).abs().max() <= 1e-5


def test_needed_reads_every_stream_where_a_layer_steers_one_that_is_read():
    model, _ = three_streams()
    every = {"text", "image", "action"}
    assert needed(model.gats, every, (), ("image",), everything=False) == [(every, {"image"}), ({"image"}, set())]
    assert needed(model.gats, every, ("action",), (), everything=False) == [
        (every, {"image", "action"}),
        (every, {"action"}),
    ]
    assert needed(model.gats, every, (), ("image",), everything=True) == [(every, {"image", "action"}), (every, set())]


def test_work_that_feeds_nothing_read_is_skipped(monkeypatch):
    """A finder's read-out (no outputs, one stream gathered at the last GATS layer), in a parallel
    forward and in a session step that is not kept, skips the last layer and equals the full run."""
    model, inputs, steps = _random_episode(0)
    full = model(inputs, steps, gathered=("image",))["image" + GATHERED]
    t = int(steps["image"][0])
    fed = {n: inputs[n][:, steps[n] == t] for n in ("image", "action")}
    sessions = [model.session(batch_size=2, outputs=outputs, gathered=("image",)) for outputs in (None, ())]
    for session in sessions:
        session.step({"text": inputs["text"]}, steps={"text": steps["text"]})
    whole = sessions[0].step(fed, step=t, commit=False)["image" + GATHERED]
    monkeypatch.setattr(model.gats.layers[-1], "run", lambda *args: pytest.fail("the last layer steers nothing read"))
    assert torch.equal(model(inputs, steps, outputs=(), gathered=("image",))["image" + GATHERED], full)
    # to float rounding: the first layer then steers the image alone, not in one pass with the action
    # tokens of its step (GATSLayer._steer_step)
    assert (sessions[1].step(fed, step=t, commit=False)["image" + GATHERED] - whole).abs().max() <= 1e-6
    assert (whole - full[:, steps["image"] == t]).abs().max() <= 1e-5  # a session against the parallel forward
