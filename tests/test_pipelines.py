import numpy as np
import pytest
import torch
from PIL import Image
from test_bimodal import tiny_bimodal
from test_vit import tiny_vit

from gats_mm.inference.captioning import caption_images
from gats_mm.inference.pipelines import Captioner, TextToImage, resolve_device
from gats_mm.inference.text_to_image import DEFAULT_CANDIDATES, DEFAULT_TEMPERATURE, generate_images
from gats_mm.models.bimodal import Bimodal
from gats_mm.models.vq import VQTokenizer

PROMPTS = ["An image of a red cube in the center.", "An image of a blue moon at the top left."]


@pytest.fixture(scope="module")
def pipes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bimodal")
    tiny_bimodal().save_pretrained(folder)
    return TextToImage.from_pretrained(folder, device="cpu"), Captioner.from_pretrained(folder, device="cpu")


def test_text_to_image_returns_pil_images_equal_to_the_functions(pipes):
    draw, _ = pipes
    one = draw(PROMPTS[0], iterations=3, seed=5)
    many = draw(PROMPTS, iterations=3, seed=5)
    assert isinstance(one, Image.Image) and one.size == (64, 64) and one.mode == "RGB"
    assert isinstance(many, list) and len(many) == 2
    expected = generate_images(
        draw.model, draw.vq, PROMPTS, 3, seed=5, candidates=DEFAULT_CANDIDATES, temperature=DEFAULT_TEMPERATURE
    )
    assert all(np.array_equal(np.asarray(image), e) for image, e in zip(many, expected, strict=True))
    once = draw(PROMPTS, iterations=3, seed=5, candidates=1)
    assert np.array_equal(
        np.asarray(once[0]),
        generate_images(draw.model, draw.vq, PROMPTS, 3, seed=5, temperature=DEFAULT_TEMPERATURE)[0],
    )
    with pytest.raises(ValueError, match="candidates"):
        draw(PROMPTS[0], candidates=0)
    with pytest.raises(ValueError, match="iterations"):
        draw(PROMPTS[0], iterations=0)
    with pytest.raises(ValueError, match="guidance"):
        draw(PROMPTS[0], guidance_scale=-1)


def test_the_captioner_takes_paths_pil_images_and_arrays_alike(pipes, tmp_path):
    draw, caption = pipes
    images = draw(PROMPTS, iterations=2)
    images[0].save(tmp_path / "a.png")
    array = np.asarray(images[0])
    texts = [caption(tmp_path / "a.png", max_tokens=4), caption(images[0], max_tokens=4), caption(array, max_tokens=4)]
    assert len(set(texts)) == 1 and texts[0].startswith("An image of")
    batch = caption(np.stack([np.asarray(i) for i in images]), max_tokens=4)
    assert batch == caption(images, max_tokens=4) and batch[0] == texts[0]
    results = caption(images, max_tokens=4, details=True)
    direct = caption_images(caption.model, caption.vq, np.stack([np.asarray(i) for i in images]), max_tokens=4)
    assert results == direct and all(len(r.tokens) == len(r.log_probs) for r in results)
    assert all(isinstance(r.parses, bool) for r in results)
    with pytest.raises(ValueError, match="max_tokens"):
        caption(images[0], max_tokens=0)


def test_a_caption_that_does_not_parse_says_so(pipes):
    _, caption = pipes
    result = caption(np.zeros((64, 64, 3), np.uint8), max_tokens=2, details=True)  # two tokens: no sentence
    assert result.parses is False


def test_a_vit_draws_once_unless_a_bimodal_reader_chooses(tmp_path):
    vit, reader = tiny_vit(), tiny_bimodal()
    vq = VQTokenizer.from_pretrained()
    alone = TextToImage(vit, vq)
    assert alone.reader is None
    assert np.array_equal(
        np.asarray(alone(PROMPTS[0], iterations=2)),
        generate_images(vit, vq, PROMPTS[:1], 2, temperature=DEFAULT_TEMPERATURE)[0],
    )
    read = TextToImage(vit, vq, reader)
    expected = generate_images(
        vit, vq, PROMPTS[:1], 2, candidates=DEFAULT_CANDIDATES, reader=reader, temperature=DEFAULT_TEMPERATURE
    )[0]
    assert np.array_equal(np.asarray(read(PROMPTS[0], iterations=2)), expected)
    with pytest.raises(ValueError, match="must be a bimodal model"):
        TextToImage(vit, vq, vit)
    vit.save_pretrained(tmp_path / "vit")
    reader.save_pretrained(tmp_path / "reader")
    loaded = TextToImage.from_pretrained(tmp_path / "vit", device="cpu", reader=tmp_path / "reader")
    assert isinstance(loaded.reader, Bimodal) and TextToImage.from_pretrained(tmp_path / "vit").reader is None


def test_the_captioner_refuses_a_model_that_cannot_caption():
    with pytest.raises(ValueError, match="bimodal"):
        Captioner(tiny_vit(), VQTokenizer.from_pretrained())


def test_devices_are_resolved_or_refused():
    assert resolve_device(None).type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="unknown device"):
        resolve_device("abacus")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no such CUDA device"):
            resolve_device("cuda")


def test_the_shipped_pipelines_load_with_no_arguments():
    draw, caption = TextToImage.from_pretrained(device="cpu"), Captioner.from_pretrained(device="cpu")
    assert draw.device == caption.device == torch.device("cpu")
