import json

import numpy as np
import pytest
import torch
from helpers import randomize_scatter
from PIL import Image
from test_vit import tiny_vit

from gats_mm.cli import main
from gats_mm.core.checkpoint import CheckpointError
from gats_mm.core.maskgit import mask_tokens, maskgit_loss
from gats_mm.evaluate.caption import (
    attribute_f1,
    exact_rate,
    read,
    shape_hits,
    shape_word_at,
    teacher_forced_shape,
)
from gats_mm.inference.captioning import caption_images, lm_alone, prompt_ids
from gats_mm.models.bimodal import Bimodal, load_model, swap
from gats_mm.models.language_model import next_token_loss
from gats_mm.models.text import tokenize
from gats_mm.models.vit import CODEBOOK, MASK_CODE, ViT
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_LM
from gats_mm.train.bimodal import train_bimodal
from gats_mm.train.text_image import block_codes, image_codes
from gats_mm.world.dataset import build
from gats_mm.world.description import Block, Scene
from gats_mm.world.splits import split_scene

CAPTIONS = ["An image of a red cube in the center.", "An image of a blue moon at the top left and a green star."]


def tiny_bimodal(seed: int = 0) -> Bimodal:
    model = swap(tiny_vit(seed), width=32, heads=4)
    randomize_scatter(model.gats, std=0.05)
    return model.eval()


@pytest.fixture(scope="module")
def vq():
    return VQTokenizer.from_pretrained()


def test_the_swap_keeps_both_models_frozen_and_builds_a_new_gats():
    vit = tiny_vit()
    model = swap(vit, width=32, heads=4)
    assert model.lm is vit.lm and model.vision is vit.vision and model.gats is not vit.gats
    assert not any(p.requires_grad for p in [*model.lm.parameters(), *model.vision.parameters()])
    assert all(m.steered for m in model.gats.modalities.values())
    assert model.gats.config["width"] == 32 != vit.gats.config["width"]
    assert model.gats.modalities["image"].grid == vit.vision.config["patch_grid"]  # recency starts at the patches


def test_both_passes_move_the_same_gats_parameters():
    model = tiny_bimodal()
    text, mask = tokenize(CAPTIONS)
    codes = torch.randint(0, CODEBOOK, (2, 256), generator=torch.Generator().manual_seed(0))
    inputs, masked = mask_tokens(codes, MASK_CODE, torch.Generator().manual_seed(1))
    grads = []
    for loss in (
        lambda: maskgit_loss(model(text, mask, inputs), codes, masked),
        lambda: next_token_loss(model.caption_logits(codes, text, mask), text, mask),
    ):
        model.zero_grad()
        loss().backward()
        grads.append({n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0})
    gats = {n for n, _ in model.named_parameters() if n.startswith("model.gats.")}
    assert grads[0] <= gats and grads[1] <= gats  # only GATS trains
    shared = grads[0] & grads[1]
    assert any("key_value" in n for n in shared) and any("mlp" in n for n in shared)


def test_caption_decoding_with_and_without_the_cache_agree():
    model = tiny_bimodal()
    codes = torch.randint(0, CODEBOOK, (3, 256), generator=torch.Generator().manual_seed(0))
    cached = model.caption(codes, prompt_ids(), max_tokens=12)
    direct = model.caption(codes, prompt_ids(), max_tokens=12, cache=False)
    assert [c.ids for c in cached] == [c.ids for c in direct]
    for a, b in zip(cached, direct, strict=True):
        np.testing.assert_allclose(a.log_probs, b.log_probs, atol=1e-4)
    sampled = model.caption(
        codes, prompt_ids(), 12, temperature=1.0, top_k=5, generator=torch.Generator().manual_seed(0)
    )
    again = model.caption(codes, prompt_ids(), 12, temperature=1.0, top_k=5, generator=torch.Generator().manual_seed(0))
    assert [c.ids for c in sampled] == [c.ids for c in again]


def test_captions_start_with_the_prompt_and_the_lm_alone_ignores_the_image(vq):
    model = tiny_bimodal()
    images = np.zeros((2, 64, 64, 3), np.uint8)
    images[1] = 255
    results = caption_images(model, vq, images, max_tokens=8)
    assert all(r.text.startswith("An image of") and len(r.tokens) == len(r.log_probs) <= 8 for r in results)
    assert lm_alone(model).startswith("An image of")


def test_a_few_bimodal_steps_lower_both_losses(tmp_path):
    build(tmp_path / "train", 48, seed=0, workers=1, progress=False)
    build(tmp_path / "val", 16, seed=0, split="val", workers=1, progress=False)
    tiny_vit().save_pretrained(tmp_path / "vit")
    model = train_bimodal(
        tmp_path / "train",
        tmp_path / "val",
        tmp_path / "bimodal",
        tmp_path / "vit",
        steps=20,
        batch_size=8,
        lr=3e-3,
        warmup=4,
        gats={"width": 32, "heads": 4},
        val_images=16,
        log_every=10,
        save_every=10,
        log=tmp_path / "log.jsonl",
        progress=False,
    )
    lines = (json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines())
    first, last = (r for r in lines if "val_loss" in r)
    assert last["val_loss"] < first["val_loss"] and last["val_caption_loss"] < first["val_caption_loss"]
    assert {"maskgit_loss", "caption_loss", "val_loss_unconditional"} <= set(last)
    loaded = load_model(tmp_path / "bimodal")
    assert isinstance(loaded, Bimodal)
    assert all(torch.equal(a, b) for a, b in zip(model.gats.parameters(), loaded.gats.parameters(), strict=True))
    assert type(load_model(tmp_path / "vit")) is ViT
    with pytest.raises(CheckpointError, match="not a text-image model"):
        load_model(DEFAULT_LM)


def test_init_goes_on_from_a_bimodal_checkpoint(tmp_path):
    build(tmp_path / "train", 8, seed=0, workers=1, progress=False)
    build(tmp_path / "val", 8, seed=0, split="val", workers=1, progress=False)
    start = tiny_bimodal()  # GATS width 32, the preset's is 128
    start.save_pretrained(tmp_path / "start")
    run = dict(steps=2, batch_size=4, warmup=1, val_images=8, log=tmp_path / "log.jsonl", progress=False)
    with pytest.raises(ValueError, match="--init takes"):
        train_bimodal(
            tmp_path / "train", tmp_path / "val", tmp_path / "out", gats={"width": 64}, init=tmp_path / "start"
        )
    model = train_bimodal(
        tmp_path / "train", tmp_path / "val", tmp_path / "out", lr=0.0, init=tmp_path / "start", **run
    )
    assert model.gats.config == start.gats.config
    assert all(torch.equal(a, b) for a, b in zip(model.gats.parameters(), start.gats.parameters(), strict=True))


def test_a_pass_weighted_zero_is_not_run(tmp_path):
    build(tmp_path / "train", 8, seed=0, workers=1, progress=False)
    build(tmp_path / "val", 8, seed=0, split="val", workers=1, progress=False)
    tiny_vit().save_pretrained(tmp_path / "vit")
    for name, weights in (("caption", {"maskgit_weight": 0.0}), ("maskgit", {"caption_weight": 0.0})):
        log = tmp_path / f"{name}.jsonl"
        train_bimodal(
            tmp_path / "train", tmp_path / "val", tmp_path / name, tmp_path / "vit", steps=2, batch_size=4,
            gats={"width": 32, "heads": 4}, val_images=8, log=log, progress=False, **weights,
        )  # fmt: skip
        rows = [json.loads(line) for line in log.read_text().splitlines()]
        assert all({f"{name}_loss"} == {"maskgit_loss", "caption_loss"} & set(row) for row in rows)
        assert all(row["loss"] == row[f"{name}_loss"] for row in rows)


def test_block_codes_are_weighted_in_the_image_loss(tmp_path):
    build(tmp_path / "train", 16, seed=0, workers=1, progress=False)
    build(tmp_path / "val", 8, seed=0, split="val", workers=1, progress=False)
    tiny_vit().save_pretrained(tmp_path / "vit")
    codes, _ = image_codes(tmp_path / "train", progress=False)
    blocks = block_codes(tmp_path / "train", codes)
    table = int(np.bincount(codes.ravel().astype(np.int64)).argmax())  # the most frequent code is the table's
    assert blocks.any() and not blocks[table]
    losses = {}
    for weight in (1.0, 5.0):  # lr 0: the same model and batches, so only the weighting differs
        log = tmp_path / f"log{weight}.jsonl"
        train_bimodal(
            tmp_path / "train", tmp_path / "val", tmp_path / f"out{weight}", tmp_path / "vit", steps=2, batch_size=4,
            lr=0.0, gats={"width": 32, "heads": 4}, val_images=8, log=log, progress=False, block_weight=weight,
        )  # fmt: skip
        losses[weight] = [json.loads(line)["maskgit_loss"] for line in log.read_text().splitlines()]
    assert losses[1.0] != losses[5.0]
    with pytest.raises(ValueError, match="block codes' weight"):
        train_bimodal(tmp_path / "train", tmp_path / "val", tmp_path / "bad", tmp_path / "vit", block_weight=0.5)


def test_caption_scoring():
    red = Block("red", "cube", -0.6, 0.6)
    scene = Scene((red,))
    right = read("An image of a red cube in the top left corner.")
    wrong_shape = read("An image of a red star in the top left corner.")
    assert read("An image of a red") is None
    assert exact_rate([scene, scene], [right, wrong_shape]) == 0.5
    f1 = attribute_f1([scene, scene], [right, wrong_shape])
    assert f1["color"] == f1["cell"] == 1.0 and f1["shape"] == 0.5
    assert attribute_f1([scene], [None]) == {"color": 0.0, "shape": 0.0, "cell": 0.0}


def test_teacher_forced_shape_reads_the_shape_word_position():
    red, orange = Block("red", "cube", -0.6, 0.6), Block("orange", "star", 0.6, -0.6)
    text = "An image of a red square in the top left corner and an orange star at the bottom right."
    assert text[shape_word_at(text, red) :].startswith("square in")
    assert text[shape_word_at(text, orange) :].startswith("star at")
    with pytest.raises(ValueError, match="exactly once"):
        shape_word_at(text, Block("red", "star", 0.0, 0.0))

    class Scorer(Bimodal):  # next-token logits from the caption itself: an oracle, or always "star"
        def __init__(self, oracle: bool):
            torch.nn.Module.__init__(self)
            self.language, self.oracle = "lm", oracle

        def caption_logits(self, image, text, text_mask):
            nxt = torch.cat([text[:, 1:], text[:, :1]], 1) if self.oracle else torch.full_like(text, star)
            return torch.nn.functional.one_hot(nxt, 256).float() * 10

    star = int(tokenize(["a star"])[0][0, 2])
    scenes = [split_scene("test", 0, i, max_blocks=2) for i in range(40)]
    codes = torch.zeros(40, 256, dtype=torch.long)
    assert teacher_forced_shape(Scorer(oracle=True), codes, scenes, seed=0) == 1.0
    no_star = [s for s in scenes if all(b.shape != "star" for b in s.blocks)]
    assert no_star and teacher_forced_shape(Scorer(oracle=False), codes[: len(no_star)], no_star, seed=0) == 0.0
    hits = shape_hits(Scorer(oracle=False), codes, scenes, seed=0)  # block by block, in the scenes' order
    assert hits == [[b.shape == "star" for b in s.blocks] for s in scenes] and any(map(any, hits))


def test_cli_captions_files_and_refuses_a_vit(tmp_path, capsys):
    tiny_bimodal().save_pretrained(tmp_path / "bimodal")
    tiny_vit().save_pretrained(tmp_path / "vit")
    Image.new("RGB", (200, 120), (200, 30, 30)).save(tmp_path / "red.jpg")
    Image.new("RGBA", (64, 64), (0, 0, 255, 255)).save(tmp_path / "blue.png")
    assert (
        main(["caption", str(tmp_path / "red.jpg"), "--checkpoint", str(tmp_path / "bimodal"), "--max-tokens", "5"])
        == 0
    )
    assert capsys.readouterr().out.startswith("An image of")
    args = [str(tmp_path / "red.jpg"), str(tmp_path / "blue.png"), "--checkpoint", str(tmp_path / "bimodal"), "--json"]
    assert main(["caption", *args, "--max-tokens", "5"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["image"] for r in rows] == [str(tmp_path / "red.jpg"), str(tmp_path / "blue.png")]
    assert all(len(r["tokens"]) == len(r["log_probs"]) for r in rows)
    assert main(["caption", str(tmp_path / "red.jpg"), "--checkpoint", str(tmp_path / "vit")]) == 2
    assert (
        main(["caption", str(tmp_path / "missing.png"), "--checkpoint", str(tmp_path / "bimodal")]) == 1
    )  # that file failed
    errors = capsys.readouterr().err.splitlines()
    assert "captioning needs a bimodal" in errors[0] and "no such file" in errors[1]


def test_caption_and_cycle_evaluations_report_their_keys(vq):
    from gats_mm.evaluate.caption import evaluate_caption, evaluate_cycle

    model = tiny_bimodal()
    result = evaluate_caption(model, vq, n=4)
    assert result["lm_alone_caption"].startswith("An image of")
    for which in ("test", "compositional"):
        figures = result[which]
        assert {"one_block_exact", "two_block_exact", "attribute_f1", "lm_alone_exact", "parsed"} <= set(figures)
        assert figures["n"] == 4 and 0.0 <= figures["attribute_f1"] <= 1.0
        assert 0.0 <= figures["teacher_forced_shape"] <= 1.0
    cycle = evaluate_cycle(model, vq, n=2, iterations=2)
    for which in ("test", "compositional"):
        assert 0.0 <= cycle[which]["drawn_and_cycle_exact"] <= cycle[which]["cycle_exact"] <= 1.0
        assert cycle[which]["n"] == 2 and "one_block_drawn_and_cycle_exact" in cycle[which]
