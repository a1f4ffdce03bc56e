"""Choosing among candidate drawings by the bimodal model's own reading of them (section 5.1,
pass (b)): the score, the choice, and the way generation, the loop and the command line use it."""

import numpy as np
import pytest
import torch
from test_bimodal import tiny_bimodal
from test_vit import tiny_vit

from gats_mm.cli import main
from gats_mm.inference.loop import Loop
from gats_mm.inference.text_to_image import (
    DEFAULT_TEMPERATURE,
    MAX_CANDIDATES,
    MAX_TEMPERATURE,
    check_generation,
    choose,
    generate_images,
)
from gats_mm.models.bimodal import load_model
from gats_mm.models.language_model import next_token_loss
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_BIMODAL
from gats_mm.world.description import Block, Scene
from gats_mm.world.scene import render

PROMPTS = ["An image of a red cube in the center.", "An image of a blue moon at the top left and a green star."]


@pytest.fixture(scope="module")
def vq():
    return VQTokenizer.from_pretrained()


def test_the_score_is_the_captions_log_likelihood_and_ignores_padding(vq):
    model = tiny_bimodal()
    codes = torch.randint(0, 512, (2, model.image_tokens), generator=torch.Generator().manual_seed(0))
    ids, mask = model.tokenize(PROMPTS)
    scores = model.caption_log_likelihood(codes, ids, mask)
    for row in range(2):
        logits = model.caption_logits(codes[row : row + 1], ids[row : row + 1], mask[row : row + 1])
        expected = -next_token_loss(logits, ids[row : row + 1], mask[row : row + 1], reduction="sum")
        assert torch.allclose(scores[row], expected, atol=1e-4)
    alone = model.caption_log_likelihood(codes[:1], *(t[:1, : int(mask[0].sum())] for t in (ids, mask)))
    assert torch.allclose(alone, scores[:1], atol=1e-4)  # the first caption is the shorter, padded one


def test_generation_with_candidates_keeps_the_drawing_choose_prefers(vq):
    model = tiny_bimodal()
    drawn = generate_images(model, vq, [p for p in PROMPTS for _ in range(3)], iterations=2, seed=4)
    kept, scores = choose(model, vq, PROMPTS, drawn.reshape(2, 3, *drawn.shape[1:]))
    assert scores.shape == (2, 3)
    assert np.array_equal(kept, drawn.reshape(2, 3, *drawn.shape[1:])[[0, 1], scores.argmax(1).numpy()])
    assert np.array_equal(generate_images(model, vq, PROMPTS, iterations=2, seed=4, candidates=3), kept)


def test_the_shipped_model_reads_its_prompt_in_the_scene_it_names(vq):
    """Of a render of the prompt's scene and renders of other scenes, the shipped bimodal model
    finds the prompt likeliest as the caption of the right one."""
    model = load_model(DEFAULT_BIMODAL).eval()
    scenes = [
        Scene((Block("red", "cube", 0.0, 0.0),)),
        Scene((Block("blue", "cube", 0.0, 0.0),)),
        Scene((Block("red", "cube", -0.6, 0.6),)),
        Scene((Block("yellow", "circle", 0.6, -0.6),)),
    ]
    renders = np.stack([render(scene, vq.config.image_size) for scene in scenes])
    kept, scores = choose(model, vq, ["An image of a red cube in the center."], renders[None])
    assert int(scores.argmax()) == 0 and np.array_equal(kept[0], renders[0])


def test_a_model_that_cannot_read_needs_a_reader(vq):
    vit, reader = tiny_vit(), tiny_bimodal()
    with pytest.raises(ValueError, match="needs a bimodal model"):
        generate_images(vit, vq, PROMPTS[:1], iterations=2, candidates=2)
    assert generate_images(vit, vq, PROMPTS[:1], iterations=2, candidates=2, reader=reader).shape == (1, 64, 64, 3)
    for bad in (0, MAX_CANDIDATES + 1, 2.5):
        with pytest.raises(ValueError, match="candidates"):
            check_generation(8, 1.0, bad)
    for bad in (-0.1, MAX_TEMPERATURE + 1):
        with pytest.raises(ValueError, match="temperature"):
            check_generation(8, 1.0, 1, bad)


def test_the_loop_streams_every_candidate_then_the_chosen_ones(vq):
    loop = Loop(tiny_bimodal(), vq)
    frames = list(loop.generate(PROMPTS[0], iterations=3, seed=2, samples=2, candidates=3))
    assert [len(images) for _, images in frames] == [6, 6, 6, 2]
    chosen = generate_images(loop.model, vq, [PROMPTS[0]] * 2, 3, seed=2, candidates=3, temperature=DEFAULT_TEMPERATURE)
    assert np.array_equal(frames[-1][1], chosen)


def test_cli_generates_with_candidates_and_refuses_a_vit_alone(tmp_path, capsys):
    out = tmp_path / "star.png"
    assert main(["generate", PROMPTS[0], "-o", str(out), "--iterations", "2", "--candidates", "2",
                 "--checkpoint", str(DEFAULT_BIMODAL)]) == 0  # fmt: skip
    assert out.is_file()
    with pytest.raises(SystemExit) as stop:
        main(["generate", PROMPTS[0], "-o", str(out), "--candidates", "0"])
    assert stop.value.code == 2 and "--candidates" in capsys.readouterr().err
