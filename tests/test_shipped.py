"""The shipped models load and score as they did when these figures were taken.

Each model of ``checkpoints/tiny`` and each tokenizer of ``tokenizers/`` runs once on a fixed,
seeded input; the sums and first values of its outputs are compared with figures recorded when
it was shipped (for the agent and the LM and ViT of ``previous/`` it stands on, before the
package was laid out in subpackages). A change of
a checkpoint, of how one loads (a renamed or missing parameter, a config read differently) or of
a forward pass shows here. Greedy captions and seeded MaskGIT codes are compared exactly.
"""

import numpy as np
import pytest
import torch

from gats_mm.agent.policy import Agent
from gats_mm.core.transformer import Transformer
from gats_mm.images import load_image
from gats_mm.inference.captioning import caption_images
from gats_mm.inference.text_to_image import encode_prompts
from gats_mm.models.bimodal import Bimodal
from gats_mm.models.language_model import tied_logits
from gats_mm.models.text import encode, load_tokenizer
from gats_mm.models.vit import MASK_CODE, ViT
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import CHECKPOINTS, DEFAULT_AGENT, DEFAULT_BIMODAL, DEFAULT_LM, DEFAULT_VIT, DEFAULT_VQ, PACKAGE

EXAMPLE_IMAGES = sorted((PACKAGE / "demo" / "examples").glob("*.png"))
PROMPT = "An image of a red star in the top left corner."
# The LM, ViT and tokenizer the shipped agent was trained with, kept beside the newer ones.
PREVIOUS = CHECKPOINTS / "tiny" / "previous"


def figures(t: torch.Tensor) -> list[float]:
    """Sum, sum of magnitudes and the first three values."""
    t = t.double()
    return [float(t.sum()), float(t.abs().sum()), *t.flatten()[:3].tolist()]


def close(found: list[float], recorded: list[float]) -> bool:
    return found == pytest.approx(recorded, rel=1e-4, abs=1e-4)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One thread: the same reduction order on any machine, and no contention with other work
    on the host (these tensors are small)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def inputs():
    """The seeded inputs, drawn in one order: LM ids, a caption and its mask, masked image codes,
    image codes, pixels, and an agent's two steps."""
    g = torch.Generator().manual_seed(0)
    ids = torch.randint(5, 256, (2, 12), generator=g)
    text = torch.randint(5, 256, (2, 10), generator=g)
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[1, 7:] = False
    masked = torch.randint(0, 512, (2, 256), generator=g)
    masked[:, ::3] = MASK_CODE
    codes = torch.randint(0, 512, (2, 256), generator=g)
    pixels = torch.randint(0, 256, (2, 64, 64, 3), generator=g, dtype=torch.uint8)
    frames = {"top": torch.randint(0, 512, (2, 2, 256), generator=g)}
    effector = torch.rand(2, 2, 2, generator=g) * 0.2 - 0.1
    privileged = torch.rand(2, 2, 4, generator=g) * 0.2 - 0.1
    return {
        "ids": ids, "text": text, "mask": mask, "masked": masked, "codes": codes, "pixels": pixels,
        "frames": frames, "effector": effector, "privileged": privileged,
    }  # fmt: skip


@pytest.fixture(scope="module")
def vq():
    return VQTokenizer.from_pretrained(DEFAULT_VQ).eval()


@pytest.fixture(scope="module")
def bimodal():
    return Bimodal.from_pretrained(DEFAULT_BIMODAL).eval()


def lm_figures(folder, inputs) -> list[float]:
    lm = Transformer.from_pretrained(folder).eval()
    return figures(tied_logits(lm, lm(inputs["ids"])))


def vit_figures(folder, inputs) -> tuple[list[float], int, list[int]]:
    vit = ViT.from_pretrained(folder).eval()
    logits = vit(inputs["text"], inputs["mask"], inputs["masked"])
    ids, mask = encode_prompts(vit, [PROMPT])
    codes = vit.generate(ids, mask, iterations=4, guidance=1.0, generator=torch.Generator().manual_seed(0))
    return figures(logits), int(codes.sum()), codes[0, :8].tolist()


@torch.inference_mode()
def test_the_shipped_lm_scores_as_recorded(inputs):
    assert close(lm_figures(DEFAULT_LM, inputs), [-7168.414685, 9814.318403, -1.47306, -0.395998, 2.533124])


@torch.inference_mode()
def test_the_previous_lm_scores_as_recorded(inputs):
    assert close(lm_figures(PREVIOUS / "lm", inputs), [-9153.781546, 11267.243293, -1.479829, -0.200394, 0.461562])


@torch.inference_mode()
def test_the_shipped_vit_scores_as_recorded(inputs):
    logits, total, first = vit_figures(DEFAULT_VIT, inputs)
    assert close(logits, [-220372.529407, 549830.299389, 4.697161, 2.634579, 2.046409])
    assert total == 25848 and first == [333, 88, 88, 99, 176, 88, 88, 88]


@torch.inference_mode()
def test_the_previous_vit_scores_as_recorded(inputs):
    logits, total, first = vit_figures(PREVIOUS / "vit", inputs)
    assert close(logits, [-192093.171043, 528907.014962, 2.605245, 2.528072, 2.550972])
    assert total == 26555 and first == [333, 88, 88, 88, 88, 88, 88, 88]


@torch.inference_mode()
def test_the_shipped_bimodal_scores_and_captions_as_recorded(inputs, bimodal, vq):
    logits = bimodal.caption_logits(inputs["codes"], inputs["text"], inputs["mask"])
    assert close(figures(logits), [-6203.406229, 7971.967451, -1.977919, -0.450931, 1.251486])
    images = np.stack([load_image(path) for path in EXAMPLE_IMAGES])
    captions = caption_images(bimodal, vq, images)
    assert [c.text for c in captions] == [
        "An image of a blue pentagon, top left.",
        "An image of a blue triangle in the middle.",
        "An image of a green crescent, upper left, above a green pentagon, bottom right.",
    ]
    assert close([sum(c.log_probs) for c in captions], [-3.03811, -2.91479, -6.37936])


@torch.inference_mode()
def test_the_shipped_vq_tokenizer_codes_and_decodes_as_recorded(inputs, vq):
    codes = vq.encode(inputs["pixels"])
    assert int(codes.sum()) == 151548 and codes.flatten()[:5].tolist() == [347, 315, 203, 481, 442]
    assert close(figures(vq.decode(codes)), [12374.755368, 12374.755368, 0.500373, 0.466918, 0.476624])


@torch.inference_mode()
def test_the_shipped_agent_scores_as_recorded(inputs):
    agent = Agent.from_pretrained(DEFAULT_AGENT).eval()
    valid = torch.ones(2, 2, dtype=torch.bool)
    logits, found = agent(
        inputs["text"], inputs["mask"], inputs["frames"], valid,
        effector=inputs["effector"], find=True, privileged=inputs["privileged"],
    )  # fmt: skip
    assert close(figures(logits), [-128.140805, 150.629153, -7.273866, -3.98988, -4.118524])
    assert close(figures(found.patches), [702.399497, 5059.191728, -6.666808, -6.484207, -5.979857])


def test_the_shipped_text_tokenizer_encodes_as_recorded():
    ids = encode(load_tokenizer(), PROMPT)
    assert ids == [1, 81, 110, 96, 75, 136, 131, 112, 77, 149, 106, 162, 18, 2]
