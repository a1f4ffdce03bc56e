import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
from helpers import randomize_scatter

from gats_mm.cli import main
from gats_mm.cli.common import DEFAULT_GUIDANCE as CLI_GUIDANCE
from gats_mm.core.checkpoint import CheckpointError
from gats_mm.core.transformer import Transformer
from gats_mm.evaluate.t2i import color_cell_match, placement, prompts, score, sensitivity, shape_hits
from gats_mm.inference.text_to_image import DEFAULT_GUIDANCE, encode_prompts, generate_images, tile
from gats_mm.models.bimodal import swap
from gats_mm.models.text import tokenize
from gats_mm.models.vit import CODEBOOK, IMAGE, MASK_CODE, TEXT, ViT, vision_model, vit_gats
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_LM, DEFAULT_VQ
from gats_mm.train.text_image import prepare
from gats_mm.train.vit import Stage, stage_paths, steering_text, train_vit, train_vit_schedule
from gats_mm.world.dataset import build
from gats_mm.world.description import Block, Scene
from gats_mm.world.detector import detect
from gats_mm.world.scene import render

PROMPTS = ["An image of a red cube in the center.", "An image of a blue moon at the top left and a green star."]


def tiny_vit(seed: int = 0) -> ViT:
    """The shipped LM (frozen) with a small random vision model and a GATS that does real work."""
    torch.manual_seed(seed)
    lm = Transformer.from_pretrained(DEFAULT_LM)
    vision = vision_model(width=32, depth=2, heads=2)
    vit = ViT(lm, vision, vit_gats(lm.width, vision.width, depth=2, width=16, heads=2), lm_path=DEFAULT_LM)
    randomize_scatter(vit.gats, std=0.1)
    return vit.eval()


@pytest.fixture(scope="module")
def vq():
    return VQTokenizer.from_pretrained()


def test_only_the_vision_model_and_gats_train():
    vit = tiny_vit()
    assert not any(p.requires_grad for p in vit.lm.parameters())
    assert all(p.requires_grad for p in [*vit.vision.parameters(), *vit.gats.parameters()])
    assert not vit.gats.modalities[TEXT].steered and vit.gats.modalities[IMAGE].steered


def test_session_decoding_step_equals_the_parallel_pass():
    """The image step evaluated (uncommitted) in a session over the cached caption gives the
    parallel forward's logits, with and without the caption dropped, however often it is re-run."""
    vit = tiny_vit()
    text, mask = tokenize(PROMPTS)
    codes = torch.randint(0, CODEBOOK, (2, 256), generator=torch.Generator().manual_seed(0))
    codes[:, ::3] = MASK_CODE
    for dropped in (False, True):
        drop = torch.tensor([dropped, dropped])
        with torch.no_grad():
            expected = vit(text, mask, codes, drop)
        session = vit.model.session(2, drop={TEXT: drop})
        session.step({TEXT: text}, steps={TEXT: torch.arange(text.shape[1])}, mask={TEXT: mask})
        for _ in range(2):
            with torch.no_grad():
                hidden = session.step({IMAGE: codes}, step=text.shape[1], commit=False)[IMAGE]
            torch.testing.assert_close(vit.image_logits(hidden), expected, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(vit(text, mask, codes), vit(text, mask, codes, torch.tensor([True, True])))


def test_the_prompt_runs_through_the_lm_once_per_generation(vq):
    vit = tiny_vit()
    calls = []
    vit.lm.embed = lambda x, layout, embed=vit.lm.embed: calls.append(x.shape) or embed(x, layout)
    vision_calls = []
    vit.vision.embed = lambda x, layout, embed=vit.vision.embed: vision_calls.append(x.shape) or embed(x, layout)
    generate_images(vit, vq, PROMPTS, iterations=6, guidance=2.0)
    assert len(calls) == 1 and len(vision_calls) == 6
    assert calls[0][0] == 2  # the guided batch's halves are copies below GATS: embedded once, not 4 rows


def test_generation_is_seeded_and_fills_the_image(vq):
    vit = tiny_vit()
    seen = []
    a = generate_images(vit, vq, PROMPTS, iterations=4, guidance=1.0, seed=3, on_iteration=seen.append)
    b = generate_images(vit, vq, PROMPTS, iterations=4, guidance=1.0, seed=3)
    c = generate_images(vit, vq, PROMPTS, iterations=4, guidance=1.0, seed=4)
    assert a.shape == (2, 64, 64, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert len(seen) == 4 and np.array_equal(seen[-1], a)


def test_guidance_zero_is_the_conditional_model():
    vit = tiny_vit()
    text, mask = tokenize(PROMPTS)
    plain = vit.generate(text, mask, iterations=4, guidance=0.0, generator=torch.Generator().manual_seed(0))
    again = vit.generate(text, mask, iterations=4, guidance=0.0, generator=torch.Generator().manual_seed(0))
    guided = vit.generate(text, mask, iterations=4, guidance=30.0, generator=torch.Generator().manual_seed(0))
    assert torch.equal(plain, again) and not torch.equal(plain, guided)
    assert plain.shape == (2, 256) and int(plain.max()) < CODEBOOK


def test_prompts_are_checked():
    vit = tiny_vit()
    with pytest.raises(ValueError, match="empty"):
        encode_prompts(vit, ["  "])
    with pytest.raises(ValueError, match="characters"):
        encode_prompts(vit, ["red " * 25_000])
    with pytest.raises(ValueError, match="at most 64"):
        encode_prompts(vit, ["An image of " + "a red cube, " * 20])


def test_checkpoint_round_trip_is_exact_and_checks_the_lm(tmp_path):
    vit = tiny_vit()
    vit.save_pretrained(tmp_path / "vit")
    loaded = ViT.from_pretrained(tmp_path / "vit")
    text, mask = tokenize(PROMPTS)
    codes = torch.full((2, 256), MASK_CODE)
    with torch.no_grad():
        assert torch.equal(vit(text, mask, codes), loaded(text, mask, codes))
    other = Transformer(vocab_size=256, width=128, depth=4, heads=4)
    other.save_pretrained(tmp_path / "other_lm")
    with pytest.raises(CheckpointError, match="not the language model"):
        ViT.from_pretrained(tmp_path / "vit", lm=tmp_path / "other_lm")
    with pytest.raises(CheckpointError, match="not a vit checkpoint"):
        ViT.from_pretrained(DEFAULT_LM)


def test_a_few_vit_steps_lower_the_maskgit_loss(tmp_path):
    build(tmp_path / "train", 48, seed=0, workers=1, progress=False)
    build(tmp_path / "val", 16, seed=0, split="val", workers=1, progress=False)
    vit = train_vit(
        tmp_path / "train",
        tmp_path / "val",
        tmp_path / "vit",
        DEFAULT_LM,
        steps=30,
        batch_size=8,
        lr=3e-3,
        warmup=5,
        vision={"width": 32, "depth": 2, "heads": 2},
        gats={"width": 16, "heads": 2},
        val_images=16,
        log_every=10,
        log=tmp_path / "log.jsonl",
        progress=False,
    )
    logged = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logged] == list(range(1, 31))
    assert all(r["grad_norm"] > 0 and r["lr"] >= 0 and r["items_per_s"] > 0 for r in logged)
    records = [r for r in logged if "val_loss" in r]
    assert [r["step"] for r in records] == [10, 20, 30]
    assert records[-1]["val_loss"] < np.log(CODEBOOK) - 0.5  # the uniform model's loss is ln 512
    assert records[-1]["val_loss"] < records[0]["val_loss"]
    loaded = ViT.from_pretrained(tmp_path / "vit")
    assert all(torch.equal(a, b) for a, b in zip(vit.vision.parameters(), loaded.vision.parameters(), strict=True))


def test_the_block_weight_reaches_the_vits_loss_and_validation_stays_unweighted(tmp_path):
    build(tmp_path / "train", 16, seed=0, workers=1, progress=False)
    build(tmp_path / "val", 8, seed=0, split="val", workers=1, progress=False)
    rows = {}
    for weight in (1.0, 5.0):  # lr 0: the same model and batches, so only the weighting differs
        log = tmp_path / f"log{weight}.jsonl"
        train_vit(
            tmp_path / "train", tmp_path / "val", tmp_path / f"out{weight}", DEFAULT_LM, steps=2, batch_size=4,
            lr=0.0, vision={"width": 32, "depth": 2, "heads": 2}, gats={"width": 16, "heads": 2}, val_images=8,
            log_every=2, log=log, progress=False, block_weight=weight,
        )  # fmt: skip
        rows[weight] = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["loss"] for r in rows[1.0]] != [r["loss"] for r in rows[5.0]]
    assert rows[1.0][-1]["val_loss"] == rows[5.0][-1]["val_loss"]
    with pytest.raises(ValueError, match="block codes' weight"):
        train_vit(tmp_path / "train", tmp_path / "val", tmp_path / "bad", DEFAULT_LM, steps=1, block_weight=0.5,
                  val_images=8, log=tmp_path / "bad.jsonl", progress=False)  # fmt: skip


def test_a_schedule_runs_its_stages_in_one_call_and_resumes_after_the_finished_ones(tmp_path, capsys):
    build(tmp_path / "train", 16, seed=0, workers=1, progress=False)
    build(tmp_path / "val", 8, seed=0, split="val", workers=1, progress=False)
    stages = (Stage(3, 3e-3, 1, "cosine", False, 0), Stage(2, 1e-3, 1, "constant", True, 1))

    def run(out: str, resume: bool = False) -> ViT:
        return train_vit_schedule(
            tmp_path / "train", tmp_path / "val", tmp_path / out, DEFAULT_LM, stages=stages,
            log=tmp_path / "runs" / out / "log.jsonl", resume=resume, vision={"width": 32, "depth": 2, "heads": 2},
            gats={"width": 16, "heads": 2}, batch_size=4, val_images=8, log_every=1, progress=False,
        )  # fmt: skip

    whole = run("a")
    first_log, first_model = stage_paths(tmp_path / "runs" / "a" / "log.jsonl", 1)
    assert [json.loads(line)["step"] for line in first_log.read_text().splitlines()] == [1, 2, 3]
    assert (first_model / "model.safetensors").is_file() and whole.gats.modalities[TEXT].steered
    second_log = stage_paths(tmp_path / "runs" / "a" / "log.jsonl", 2)[0]
    assert [json.loads(line)["step"] for line in second_log.read_text().splitlines()] == [1, 2]
    # Interrupted after the first stage: a resume keeps it and runs the second to the same weights.
    before = first_log.read_text()
    second_log.unlink()
    shutil.rmtree(second_log.with_name(second_log.name + ".states"))
    shutil.rmtree(tmp_path / "a")
    resumed = run("a", resume=True)
    assert first_log.read_text() == before
    pairs = zip(whole.state_dict().values(), resumed.state_dict().values(), strict=True)
    assert all(torch.equal(x, y) for x, y in pairs)
    logged = second_log.read_text()
    run("a", resume=True)  # a finished schedule: nothing is trained again
    assert second_log.read_text() == logged
    elsewhere = ["--out", str(tmp_path / "b"), "--log", str(tmp_path / "b.jsonl")]
    assert main(["train", "vit", "--data", "x", "--val-data", "x", "--lr", "0.1", *elsewhere]) == 2
    assert "--lr shape one stage: give --steps too" in capsys.readouterr().err


def test_validation_is_the_same_whatever_the_runs_seed(tmp_path):
    """Runs of other seeds (a staged recipe's later stages) are validated on the same maskings."""
    build(tmp_path / "val", 8, seed=0, split="val", workers=1, progress=False)
    runs = [prepare(tmp_path / "val", tmp_path / "val", DEFAULT_VQ, 8, seed, False, tokenize) for seed in (0, 3)]
    (_, first, rng0), (_, second, rng3) = runs
    assert all(torch.equal(a, b) for x, y in zip(first, second, strict=True) for a, b in zip(x, y, strict=True))
    assert rng0.integers(1 << 30) != rng3.integers(1 << 30)  # the training batches still follow the seed


def test_a_vit_reading_with_minilm_trains_round_trips_and_generates(tmp_path, vq):
    """``language="minilm"``: MiniLM's WordPiece ids, the caption at one step, a constant
    learning rate after warm-up, a checkpoint naming MiniLM (no LM folder), exact reload."""
    build(tmp_path / "train", 16, seed=0, workers=1, progress=False)
    build(tmp_path / "val", 8, seed=0, split="val", workers=1, progress=False)
    vit = train_vit(
        tmp_path / "train", tmp_path / "val", tmp_path / "vit", DEFAULT_LM, steps=4, batch_size=4, warmup=2,
        vision={"width": 32, "depth": 2, "heads": 2}, gats={"width": 16, "heads": 2}, val_images=8, log_every=2,
        log=tmp_path / "log.jsonl", progress=False, schedule="constant", language="minilm",
    )  # fmt: skip
    rates = [json.loads(line)["lr"] for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert rates == pytest.approx([1e-3] * 4)  # warm-up 2: the rate after steps 1..4 is 1e-3
    config = json.loads((tmp_path / "vit" / "config.json").read_text())
    assert config["language"] == "minilm" and "lm" not in config
    text, mask = vit.tokenize(PROMPTS)
    assert int(text[0, 0]) == 101 and torch.equal(vit.text_steps(3, "cpu"), torch.zeros(3, dtype=torch.long))
    loaded = ViT.from_pretrained(tmp_path / "vit")
    codes = torch.full((2, 256), MASK_CODE)
    with torch.no_grad():
        assert torch.equal(vit(text, mask, codes), loaded(text, mask, codes))
    a = generate_images(loaded, vq, PROMPTS, iterations=3, seed=1)
    assert np.array_equal(a, generate_images(vit, vq, PROMPTS, iterations=3, seed=1))
    with pytest.raises(CheckpointError, match="reads text with MiniLM"):
        ViT.from_pretrained(tmp_path / "vit", lm=DEFAULT_LM)
    with pytest.raises(ValueError, match="cannot caption"):  # the GATS swap keeps the vision model only
        swap(loaded)
    lm = Transformer.from_pretrained(DEFAULT_LM)
    bimodal = swap(loaded, lm, DEFAULT_LM)
    assert bimodal.language == "lm" and bimodal.lm is lm and bimodal.vision is loaded.vision


def test_steering_the_caption_starts_from_the_gats_it_continues(tmp_path):
    """``train vit --steer-text --init``: the copied GATS gives the same logits until its new
    caption read-outs learn, and it writes into the caption stream."""
    vit = tiny_vit()
    steered = ViT(vit.lm, vit.vision, steering_text(vit.gats, True), lm_path=DEFAULT_LM)
    assert steered.gats.modalities[TEXT].steered and not vit.gats.modalities[TEXT].steered
    text, mask = tokenize(PROMPTS)
    codes = torch.full((2, 256), MASK_CODE)
    with torch.no_grad():
        assert torch.equal(vit(text, mask, codes), steered(text, mask, codes))
    readouts = [p for n, p in steered.gats.named_parameters() if ".readout.text." in n]
    with torch.no_grad():
        for p in readouts:
            p.normal_(std=0.1)
        assert not torch.equal(vit(text, mask, codes), steered(text, mask, codes))
    vit.save_pretrained(tmp_path / "vit")
    code = main(["train", "vit", "--data", str(tmp_path), "--val-data", str(tmp_path), "--init", str(tmp_path / "vit"),
                 "--width", "16", "--out", str(tmp_path / "out")])  # fmt: skip
    assert code == 2 and not (tmp_path / "out").exists()


def test_scoring_reads_colour_cell_and_shape():
    red = Block("red", "cube", -0.6, 0.6)
    blue = Block("blue", "moon", 0.6, -0.6)
    truth = Scene((red, blue))
    assert color_cell_match(truth, Scene((blue, red)))
    assert not color_cell_match(truth, Scene((red,)))
    assert not color_cell_match(truth, Scene((red, blue, Block("green", "star", 0.0, 0.0))))
    assert shape_hits(truth, Scene((red, Block("blue", "star", 0.6, -0.6)))) == 1


def test_ground_truth_renders_score_perfectly():
    """The metric can reach 1.0: the detector reads rendered prompt scenes back exactly."""
    for which in ("test", "compositional"):
        cases = prompts(40, seed=0, which=which)
        assert {len(s.blocks) for s, _ in cases} == {1, 2}
        figures = score([(scene, detect(render(scene, 64))) for scene, _ in cases])
        assert figures["one_block_exact"] == figures["two_block_exact"] == figures["shape_accuracy"] == 1.0
        assert figures["one_block_color_cell"] == figures["two_block_color_cell"] == 1.0
    wrong = Scene(tuple(replace(b, shape="star" if b.shape != "star" else "moon") for b in cases[0][0].blocks))
    assert score([(cases[0][0], wrong)])["shape_accuracy"] == 0.0


def test_placement_of_a_caption_blind_model_is_chance():
    """A fresh GATS (zero readouts) ignores the caption: every prompt gets the same prediction,
    so over the 9 cells the mass in the prompt's row and column averages exactly a third (the
    shipped models' figures are in docs/text_to_image.md)."""
    torch.manual_seed(0)
    lm = Transformer.from_pretrained(DEFAULT_LM)
    vision = vision_model(width=32, depth=2, heads=2)
    blind = placement(ViT(lm, vision, vit_gats(lm.width, vision.width, depth=2, width=16, heads=2)).eval())
    for key in ("row", "column", "cell"):
        assert blind[f"placement_{key}"] == pytest.approx(blind[f"placement_{key}_chance"], abs=1e-6)
    assert blind["placement_row_chance"] == pytest.approx(1 / 3) and blind["placement_cell_chance"] == pytest.approx(
        1 / 9
    )


def test_sensitivity_is_zero_for_a_caption_blind_model_and_not_for_one_that_reads(vq):
    """A fresh GATS ignores the caption, so changing its colour or shape word, or dropping it,
    changes nothing; with random scatters (a GATS that reads the caption) the words count."""
    torch.manual_seed(0)
    lm = Transformer.from_pretrained(DEFAULT_LM)
    vit = ViT(lm, vision_model(width=32, depth=2, heads=2), vit_gats(lm.width, 32, depth=2, width=16, heads=2)).eval()
    blind = sensitivity(vit, vq, n=8)
    assert blind["block_code_nll"] > 0
    for key in ("colour_swap_gap", "shape_swap_gap", "caption_drop_gap"):
        assert blind[key] == pytest.approx(0.0, abs=1e-6)
    randomize_scatter(vit.gats, std=1.0)
    reading = sensitivity(vit, vq, n=8)
    assert abs(reading["colour_swap_gap"]) > 1e-4 and abs(reading["caption_drop_gap"]) > 1e-4


def test_tile_lays_out_a_grid():
    images = np.zeros((5, 4, 4, 3), np.uint8)
    assert tile(images).shape == (2 * 4 + 2, 3 * 4 + 2 * 2, 3)  # 3 columns, 2 rows
    assert tile(images[:1], scale=3).shape == (12, 12, 3)


def test_cli_generates_a_png_and_refuses_bad_prompts(tmp_path, capsys):
    from PIL import Image

    tiny_vit().save_pretrained(tmp_path / "vit")
    out = tmp_path / "out" / "grid.png"
    args = ["--checkpoint", str(tmp_path / "vit"), "--iterations", "2", "--scale", "1"]
    assert main(["generate", PROMPTS[0], "-o", str(out), "--grid", "4", *args]) == 0
    assert Image.open(out).size == (2 * 64 + 2, 2 * 64 + 2)
    assert "warning" not in capsys.readouterr().err
    assert main(["generate", "", "-o", str(tmp_path / "empty.png"), *args]) == 2
    assert main(["generate", "x" * 100_000, "-o", str(tmp_path / "huge.png"), *args]) == 2
    errors = capsys.readouterr().err.splitlines()
    assert len(errors) == 2 and "empty" in errors[0] and "characters" in errors[1]
    assert not (tmp_path / "empty.png").exists() and not (tmp_path / "huge.png").exists()
    # A prompt outside the grammar is drawn, with a warning; the old flag name still works, and says so.
    assert main(["generate", "hello", "-o", str(tmp_path / "hello.png"), *args[:2], "--steps", "2"]) == 0
    warnings = capsys.readouterr().err.splitlines()
    assert len(warnings) == 2 and "use --iterations" in warnings[0] and "outside the world's grammar" in warnings[1]
    assert (tmp_path / "hello.png").is_file()
    assert main(["generate", PROMPTS[0], "-o", str(tmp_path / "no_suffix"), *args]) == 2
    assert "give an image file name" in capsys.readouterr().err
    assert CLI_GUIDANCE == DEFAULT_GUIDANCE


def test_cli_eval_t2i_writes_every_key(tmp_path, capsys):
    tiny_vit().save_pretrained(tmp_path / "vit")
    out = tmp_path / "t2i.json"
    assert (
        main(
            ["eval", "t2i", "--checkpoint", str(tmp_path / "vit"), "--n", "6", "--iterations", "2", "--json", str(out)]
        )
        == 0
    )
    result = json.loads(out.read_text())
    for which in ("test", "compositional"):
        keys = ("one_block_exact", "two_block_exact", "one_block_color_cell", "shape_accuracy", "shape_swap_gap")
        assert set(keys) | {"unconditional_exact", "n"} <= set(result[which]) and result[which]["n"] == 6
    assert {"placement_cell", "guidance", "steps", "candidates", "seed"} <= set(result) and result["steps"] == 2
    assert result["candidates"] == 1  # a ViT alone cannot choose among drawings
