import pytest
import torch
from helpers import three_streams

from gats_mm.core.decoding import Decoder


def _prefilled(contexts, gats_contexts, drop=None, outputs=None):
    """A session of three random streams fed a 3-token instruction, then a frame and actions."""
    model, _ = three_streams(contexts, gats_contexts, steered=(True, True, True), seed=3)
    g = torch.Generator().manual_seed(0)
    session = model.session(batch_size=2, drop=drop, outputs=outputs)
    session.step({"text": torch.randint(0, 50, (2, 3), generator=g)}, steps={"text": torch.arange(3)})
    frame = {"image": torch.randint(0, 40, (2, 4), generator=g), "action": torch.randn(2, 2, 16, generator=g)}
    session.step(frame, step=3)
    return model, session


@pytest.mark.parametrize(
    ("contexts", "gats_contexts", "drop"),
    [
        ((None, 2, 3), (4, 6, 3), None),  # the text window slides after one decoded token
        ((2, 2, 3), (2, 3, 1), {"image": torch.tensor([True, False])}),  # bounded LM context, image dropped in row 0
    ],
)
def test_a_decoder_equals_stepping_the_session_and_hands_it_back(contexts, gats_contexts, drop):
    tokens = torch.randint(0, 50, (2, 7), generator=torch.Generator().manual_seed(1))
    _, reference = _prefilled(contexts, gats_contexts, drop)
    _, session = _prefilled(contexts, gats_contexts, drop)
    decoder = Decoder(session, "text", capacity=7)
    with torch.inference_mode():
        for i in range(7):
            expected = reference.step({"text": tokens[:, i : i + 1]}, step=4 + i)["text"]
            assert (decoder.step(tokens[:, i : i + 1]) - expected).abs().max() <= 1e-5
        with pytest.raises(ValueError, match="full"):
            decoder.step(tokens[:, :1])
        with pytest.raises(ValueError, match="close"):
            session.step({"text": tokens[:, :1]}, step=11)
        decoder.close()
        # The session goes on as if it had stepped the tokens itself.
        assert session.last_step == reference.last_step == 10
        assert session.cache_size() == reference.cache_size()
        g = torch.Generator().manual_seed(2)
        frame = {"image": torch.randint(0, 40, (2, 4), generator=g), "action": torch.randn(2, 2, 16, generator=g)}
        expected = reference.step(frame, step=11)
        got = session.step(frame, step=11)
        for name in expected:
            assert (got[name] - expected[name]).abs().max() <= 1e-5, name
        again = {"text": tokens[:, :2]}
        assert (session.step(again, step=12)["text"] - reference.step(again, step=12)["text"]).abs().max() <= 1e-5


def test_a_decoder_refuses_what_it_cannot_decode():
    model, session = _prefilled((None, 2, 3), (4, 6, 3))
    with pytest.raises(ValueError, match="takes embeddings"):
        Decoder(session, "action", capacity=4)
    with pytest.raises(ValueError, match="no stream"):
        Decoder(session, "audio", capacity=4)
    with pytest.raises(ValueError, match="capacity"):
        Decoder(session, "text", capacity=0)
    decoder = Decoder(session, "text", capacity=4)
    with pytest.raises(ValueError, match="another decoder"):
        Decoder(session, "text", capacity=4)
    with pytest.raises(ValueError, match=r"tokens \[2, 1\]"):
        decoder.step(torch.zeros(2, 2, dtype=torch.long))
    decoder.close()
    with pytest.raises(ValueError, match="closed"):
        decoder.step(torch.zeros(2, 1, dtype=torch.long))
    _, dropped = _prefilled((None, 2, 3), (4, 6, 3), drop={"text": torch.tensor([False, True])})
    with pytest.raises(ValueError, match="drops it"):
        Decoder(dropped, "text", capacity=4)
    _, silent = _prefilled((None, 2, 3), (4, 6, 3), outputs=("action",))
    with pytest.raises(ValueError, match="does not output it"):
        Decoder(silent, "text", capacity=4)
    copies = model.session(batch_size=2, copies=2)
    copies.step({"text": torch.ones(2, 3, dtype=torch.long)}, step=0)
    with pytest.raises(ValueError, match="copies"):
        Decoder(copies, "text", capacity=4)
    padded = model.session(batch_size=2)
    mask = torch.tensor([[True, True, True], [True, True, False]])
    padded.step({"text": torch.ones(2, 3, dtype=torch.long)}, step=0, mask={"text": mask})
    with pytest.raises(ValueError, match="without padding"):
        Decoder(padded, "text", capacity=4)
    with pytest.raises(ValueError, match="not been fed"):
        Decoder(model.session(batch_size=2), "text", capacity=4)
