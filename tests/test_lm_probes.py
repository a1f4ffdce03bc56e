"""The language model's attribute probes (gats_mm.evaluate.lm), on a tiny untrained LM."""

import json

import torch

from gats_mm import Transformer
from gats_mm.cli import main
from gats_mm.evaluate.lm import attribute_probes, probe_accuracy
from gats_mm.models.text import load_tokenizer


def tiny_lm(depth: int = 2) -> Transformer:
    torch.manual_seed(0)
    return Transformer(vocab_size=load_tokenizer().get_vocab_size(), width=32, depth=depth, heads=2)


def test_a_probe_reads_what_stands_out_and_not_noise():
    torch.manual_seed(0)
    labels = torch.arange(600) % 6
    signal = torch.nn.functional.one_hot(labels, 6).float() + 0.1 * torch.randn(600, 6)
    assert probe_accuracy(torch.cat([signal, torch.randn(600, 26)], 1), labels) == 1.0
    assert probe_accuracy(torch.randn(600, 32), labels) < 0.3  # chance: 1 / 6


def test_probes_find_the_changed_word_and_the_caption_s_end():
    """Layer 0 is the token embeddings: they tell the shape at the shape word (every shape word is
    its own token), and nothing at [EOS], whose embedding every caption shares."""
    figures = attribute_probes(tiny_lm(), n=240, seed=0)
    assert set(figures) == {"shape_word_cosine", "colour_word_cosine", "shape_at_word", "shape_at_end", "colour_at_end"}
    assert all(len(values) == 3 for values in figures.values())  # embeddings, after block 1, after block 2
    assert figures["shape_at_word"][0] == 1.0
    assert figures["shape_at_end"][0] < 0.35 and figures["colour_at_end"][0] < 0.35
    assert figures["shape_word_cosine"][0] < 0.5 and figures["colour_word_cosine"][0] < 0.5  # random embeddings


def test_cli_eval_lm_writes_perplexities_and_probes(tmp_path, capsys):
    tiny_lm(depth=1).save_pretrained(tmp_path / "lm")
    out = tmp_path / "lm.json"
    assert main(["eval", "lm", "--checkpoint", str(tmp_path / "lm"), "--n", "20", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["val_perplexity"] > 1 and result["test_perplexity"] > 1 and result["n"] == 20
    assert len(result["probes"]["shape_at_end"]) == 2
