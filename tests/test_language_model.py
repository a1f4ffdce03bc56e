import json

import pytest
import torch

from gats_mm import Transformer
from gats_mm.core.checkpoint import CheckpointError
from gats_mm.models.language_model import next_token_loss, tied_logits
from gats_mm.models.text import load_tokenizer, tokenize
from gats_mm.train.lm import train_lm


def test_transformer_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    model = Transformer(vocab_size=30, width=16, depth=2, heads=2, context=3)
    (tmp_path / ".m.k1ll3d").mkdir()  # what a save killed mid-write leaves under its temporary name
    model.save_pretrained(tmp_path / "m")
    assert [p.name for p in tmp_path.iterdir()] == ["m"]
    ids = torch.randint(0, 30, (2, 6))
    assert torch.equal(Transformer.from_pretrained(tmp_path / "m")(ids), model(ids))
    config = json.loads((tmp_path / "m" / "config.json").read_text())
    (tmp_path / "m" / "config.json").write_text(json.dumps(config | {"kind": "vq"}))
    with pytest.raises(CheckpointError, match="not a transformer checkpoint"):
        Transformer.from_pretrained(tmp_path / "m")
    for broken, problem in [({"depth": None}, "'depth'"), ({"heads": None, "colour": 1}, "'colour'")]:
        fields = {k: v for k, v in (config | broken).items() if v is not None}
        (tmp_path / "m" / "config.json").write_text(json.dumps(fields))
        with pytest.raises(CheckpointError, match=rf"config\.json: does not describe the model \(.*{problem}"):
            Transformer.from_pretrained(tmp_path / "m")


def test_next_token_loss_ignores_padding():
    torch.manual_seed(0)
    vocabulary = load_tokenizer().get_vocab_size()
    model = Transformer(vocab_size=vocabulary, width=16, depth=1, heads=2)
    ids, mask = tokenize(["An image of a red cube in the center.", "push the red cube left"])
    assert mask[0].all() and not mask[1].all()
    loss = next_token_loss(tied_logits(model, model(ids, mask=mask) * 0), ids, mask)
    assert torch.allclose(loss, torch.log(torch.tensor(float(vocabulary))))  # zero logits: uniform over the vocabulary
    garbage = ids.masked_fill(~mask, 7)
    assert next_token_loss(tied_logits(model, model(garbage, mask=mask)), garbage, mask) == next_token_loss(
        tied_logits(model, model(ids, mask=mask)), ids, mask
    )


def test_a_few_lm_steps_beat_the_uniform_model(tmp_path):
    model, results = train_lm(
        tmp_path / "lm", steps=40, texts=400, held_out=100, log=tmp_path / "log.jsonl", log_every=20, progress=False
    )
    vocabulary = model.tokens.num_embeddings
    assert results["val_perplexity"] < vocabulary / 2 and results["test_perplexity"] < vocabulary / 2
    lines = (tmp_path / "log.jsonl").read_text().splitlines()
    assert len(lines) == 40 and sum("val_perplexity" in line for line in lines) == 2
    assert (tmp_path / "lm" / "model.safetensors").is_file()


def test_cli_trains_the_lm_with_a_preset_and_resumes(tmp_path, capsys):
    from gats_mm.cli import main

    args = ["train", "lm", "--out", str(tmp_path / "lm"), "--steps", "3", "--texts", "50"]
    args += ["--log", str(tmp_path / "log.jsonl"), "--preset", "tiny"]
    assert main(args) == 0
    assert Transformer.from_pretrained(tmp_path / "lm").width == 128
    capsys.readouterr()
    assert main([*args, "--resume"]) == 0  # the run already reached its last step: nothing to do
    assert "already reached step 3 of 3; nothing left to do" in capsys.readouterr().out
    assert main(args) == 2  # a fresh run over it is refused
    assert "hold another run: --resume it" in capsys.readouterr().err
    assert main([*args, "--overwrite"]) == 0
