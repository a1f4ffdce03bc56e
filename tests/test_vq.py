import json

import pytest
import torch

from gats_mm.core.checkpoint import CheckpointError
from gats_mm.models.vq import GRIDS, VQConfig, VQTokenizer, psnr, reconstruction_loss

TINY = VQConfig(image_size=16, downsample=2, channels=(16, 16), code_dim=8, codebook_size=32)


def squares(n: int, seed: int = 0) -> torch.Tensor:
    """uint8 [n, 16, 16, 3]: grey tables with one coloured 6 x 6 square each."""
    g = torch.Generator().manual_seed(seed)
    images = torch.full((n, 16, 16, 3), 128, dtype=torch.uint8)
    colours = torch.tensor([[220, 30, 30], [30, 60, 230], [30, 170, 40], [235, 215, 30]], dtype=torch.uint8)
    for i in range(n):
        y, x = torch.randint(0, 10, (2,), generator=g).tolist()
        images[i, y : y + 6, x : x + 6] = colours[torch.randint(0, 4, (1,), generator=g)]
    return images


def test_encode_decode_shapes_and_dtypes():
    torch.manual_seed(0)
    model = VQTokenizer(TINY)
    codes = model.encode(squares(3))
    assert codes.shape == (3, 4, 4) and codes.dtype == torch.long
    images = model.decode(codes)
    assert images.shape == (3, 3, 16, 16) and images.min() >= 0 and images.max() <= 1
    assert VQTokenizer.to_uint8(images).shape == (3, 16, 16, 3)
    with pytest.raises(ValueError, match="images must be"):
        model.encode(torch.zeros(1, 32, 32, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="codes must lie"):
        model.decode(torch.full((1, 4, 4), 32))


def test_a_few_training_steps_lower_the_loss():
    torch.manual_seed(0)
    model = VQTokenizer(TINY)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    images = squares(64)
    losses = []
    for _ in range(40):
        reconstruction, _, commit = model(images)
        loss = reconstruction_loss(reconstruction, VQTokenizer.to_float(images)) + commit
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert sum(losses[-5:]) / 5 < 0.5 * sum(losses[:5]) / 5
    assert psnr(model.decode(model.encode(images)), VQTokenizer.to_float(images)).mean() > 15


def test_saturated_pixels_weigh_more():
    target = VQTokenizer.to_float(squares(1))
    grey_error, block_error = target.clone(), target.clone()
    grey_error[..., 0, 0] += 0.1  # a table pixel (the square never covers the corner of seed 0)
    mask = (target.amax(1) - target.amin(1)) > 0.2
    y, x = mask[0].nonzero()[0].tolist()
    block_error[..., y, x] -= 0.1
    assert reconstruction_loss(block_error, target) > 5 * reconstruction_loss(grey_error, target)


def test_checkpoint_round_trip_and_strict_loading(tmp_path):
    torch.manual_seed(0)
    model = VQTokenizer(TINY)
    model.encode(squares(8))  # initialises the codebook
    model.save_pretrained(tmp_path / "vq")
    assert sorted(p.name for p in (tmp_path / "vq").iterdir()) == ["config.json", "model.safetensors"]
    loaded = VQTokenizer.from_pretrained(tmp_path / "vq")
    assert torch.equal(loaded.encode(squares(4, seed=1)), model.encode(squares(4, seed=1)))

    with pytest.raises(CheckpointError, match="not a checkpoint folder"):
        VQTokenizer.from_pretrained(tmp_path / "missing")
    config = json.loads((tmp_path / "vq" / "config.json").read_text())
    (tmp_path / "vq" / "config.json").write_text(json.dumps(config | {"code_dim": 4}))
    with pytest.raises(CheckpointError, match=r"tensor .* is"):
        VQTokenizer.from_pretrained(tmp_path / "vq")
    (tmp_path / "vq" / "config.json").write_text(json.dumps(config | {"kind": "transformer"}))
    with pytest.raises(CheckpointError, match="not a vq checkpoint"):
        VQTokenizer.from_pretrained(tmp_path / "vq")
    (tmp_path / "vq" / "config.json").write_text(json.dumps({k: v for k, v in config.items() if k != "channels"}))
    with pytest.raises(CheckpointError, match=r"config\.json: does not describe the model \(no field 'channels'\)"):
        VQTokenizer.from_pretrained(tmp_path / "vq")
    (tmp_path / "vq" / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"config\.json: not valid JSON"):
        VQTokenizer.from_pretrained(tmp_path / "vq")
    (tmp_path / "vq" / "config.json").write_text(json.dumps(config))
    weights = tmp_path / "vq" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(CheckpointError, match=r"model\.safetensors: unreadable"):
        VQTokenizer.from_pretrained(tmp_path / "vq")


def test_shipped_grid_configurations():
    for grid, config in GRIDS.items():
        model = VQTokenizer(config)
        assert config.grid == grid
        assert model.encode(torch.zeros(1, 64, 64, 3, dtype=torch.uint8)).shape == (1, grid, grid)


def test_local_codes_see_only_their_neighbourhood():
    """With ``local`` (the shipped 16 x 16 tokenizer) a code depends on its patch and a few pixels
    around it; with GroupNorm every code depends on the whole image."""
    torch.manual_seed(0)
    image = torch.full((1, 64, 64, 3), 128, dtype=torch.uint8)
    changed = image.clone()
    changed[0, :8, :8] = 255  # a white square in the top left corner

    def moved(config):
        model = VQTokenizer(config)
        with torch.no_grad():
            a, b = (model.encoder(VQTokenizer.to_float(x) * 2 - 1) for x in (image, changed))
        return (a - b).abs().amax(1)[0] > 1e-6  # [grid, grid]: codes whose input moved

    local = moved(GRIDS[16])
    assert local[:3, :3].all() and not local[3:].any() and not local[:, 3:].any()
    assert moved(VQConfig(downsample=2, channels=(48, 96))).all()


def test_code_groups_join_chains_of_near_codes():
    from gats_mm.models.vq import code_groups

    codebook = torch.tensor([[0.0], [0.02], [0.04], [1.0], [1.01]])
    assert code_groups(codebook, 0.03).tolist() == [0, 0, 0, 3, 3]
    assert code_groups(codebook, 0.0).tolist() == [0, 1, 2, 3, 4]


def test_merged_codes_take_the_most_used_member_and_survive_a_save(tmp_path):
    from gats_mm.models.vq import code_counts, merge_codes

    torch.manual_seed(0)
    model = VQTokenizer(TINY).eval()
    images = squares(8)
    model.encode(images)  # k-means initialisation on first use is training-only; encode is not
    used = torch.bincount(model.encode(images, merged=False).flatten(), minlength=TINY.codebook_size)
    top, twin = used.argsort(descending=True)[:2].tolist()
    model.quantizer.codebook[twin] = model.quantizer.codebook[top] + 1e-4  # two codes that decode alike
    used = torch.bincount(model.encode(images, merged=False).flatten(), minlength=TINY.codebook_size)
    merged = merge_codes(model, code_counts(model, images), radius=1e-3)
    most = top if used[top] >= used[twin] else twin
    assert merged.canonical[top] == merged.canonical[twin] == most
    assert (merged.canonical != torch.arange(TINY.codebook_size)).sum() == 1
    assert torch.equal(merged.encode(images), merged.canonical[merged.encode(images, merged=False)])
    merged.save_pretrained(tmp_path / "merged")
    loaded = VQTokenizer.from_pretrained(tmp_path / "merged")
    assert loaded.config.merge_radius == 1e-3 and torch.equal(loaded.canonical, merged.canonical)
    model.save_pretrained(tmp_path / "plain")  # an unmerged checkpoint holds no map
    assert torch.equal(VQTokenizer.from_pretrained(tmp_path / "plain").canonical, torch.arange(TINY.codebook_size))
    assert torch.equal(
        merge_codes(merged, code_counts(merged, images), 0.0).canonical, torch.arange(TINY.codebook_size)
    )


def test_the_shipped_tokenizer_gives_back_the_codes_of_its_own_reconstructions():
    import numpy as np

    from gats_mm.images import load_image
    from gats_mm.paths import PACKAGE

    vq = VQTokenizer.from_pretrained()
    images = torch.from_numpy(np.stack([load_image(p) for p in sorted((PACKAGE / "demo" / "examples").glob("*.png"))]))
    codes = vq.encode(images)
    again = vq.encode(VQTokenizer.to_uint8(vq.decode(codes)))
    unmerged = vq.encode(VQTokenizer.to_uint8(vq.decode(codes)), merged=False)
    assert (again == codes).float().mean() > 0.9
    assert (unmerged == vq.encode(images, merged=False)).float().mean() < 0.6  # what the merge is for


def test_the_agent_s_tokenizer_is_the_shipped_one_unmerged():
    from gats_mm.paths import AGENT_VQ

    shipped, agents = VQTokenizer.from_pretrained(), VQTokenizer.from_pretrained(AGENT_VQ)
    weights = shipped.state_dict()
    assert agents.config.merge_radius == 0 and shipped.config.merge_radius > 0
    assert all(torch.equal(weights[name], tensor) for name, tensor in agents.state_dict().items())
    assert torch.equal(agents.canonical, torch.arange(agents.config.codebook_size))
