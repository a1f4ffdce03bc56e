"""Small builders shared by the tests."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import torch
from PIL import Image

from gats_mm import GATS, Composite, Modality, Transformer


def randomize_scatter(gats_or_layer, std: float = 0.3) -> None:
    """Give every GATS parameter random values so the layer does real work (a fresh GATS is the
    identity: its readouts are zero)."""
    generator = torch.Generator().manual_seed(1234)
    with torch.no_grad():
        for p in gats_or_layer.parameters():
            p.copy_(torch.randn(p.shape, generator=generator) * std)


def three_streams(contexts=(None, 2, 3), gats_contexts=(4, 6, 3), steered=(False, True, True), seed=0):
    """A text LM (ids), a vision model (ids) and an action model (embeddings) joined by a
    2-layer GATS with random weights. Returns (model, components)."""
    torch.manual_seed(seed)
    lm = Transformer(vocab_size=50, width=32, depth=3, heads=4, context=contexts[0])
    vit = Transformer(vocab_size=40, width=24, depth=2, heads=2, context=contexts[1])
    act = Transformer(vocab_size=None, width=16, depth=2, heads=2, context=contexts[2])
    gats = GATS(
        [
            Modality("text", width=32, context=gats_contexts[0], steered=steered[0]),
            Modality("image", width=24, context=gats_contexts[1], steered=steered[1]),
            Modality("action", width=16, context=gats_contexts[2], steered=steered[2]),
        ],
        depth=2,
        width=16,
        heads=2,
        mlp_width=32,
    )
    randomize_scatter(gats)
    return Composite({"text": lm, "image": vit, "action": act}, gats), {"text": lm, "image": vit, "action": act}


def agent_episode(batch: int, env_steps: int, text_len: int = 5, frame: int = 4, actions: int = 2, seed: int = 0):
    """Inputs and steps of an agent-like episode: an instruction at steps 0..text_len-1 (one per
    token), then per environment step a frame and some action embeddings sharing that step."""
    g = torch.Generator().manual_seed(seed)
    first = text_len
    inputs = {
        "text": torch.randint(0, 50, (batch, text_len), generator=g),
        "image": torch.randint(0, 40, (batch, env_steps * frame), generator=g),
        "action": torch.randn(batch, env_steps * actions, 16, generator=g),
    }
    steps = {
        "text": torch.arange(text_len),
        "image": torch.arange(first, first + env_steps).repeat_interleave(frame),
        "action": torch.arange(first, first + env_steps).repeat_interleave(actions),
    }
    return inputs, steps


def png_header_only(path, width, height):
    """A PNG that declares width x height but holds one compressed row: what a decompression
    bomb's header looks like, without allocating it here."""

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\0" * (3 * width + 1))
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
    return path


def written(path, data):
    path.write_bytes(data)
    return path


def saved(path, image, **kwargs):
    image.save(path, **kwargs)
    return path


def truncated_png(path):
    """The first half of a valid 64 x 64 PNG."""
    rng = np.random.default_rng(0)
    whole = saved(path.with_name("whole.png"), Image.fromarray(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)))
    return written(path, whole.read_bytes()[: whole.stat().st_size // 2])


# What a user may hand to `gats-mm caption` or the demo's upload: name -> (build the
# file in a folder, the message naming the problem, or None where it must be captioned).
USER_FILES = {
    "missing path": (lambda d: d / "missing.png", "no such file"),
    "directory": (lambda d: d, "not a file"),
    "zero-byte file": (lambda d: written(d / "empty.png", b""), "empty file"),
    "truncated PNG": (lambda d: truncated_png(d / "cut.png"), "broken image file"),
    "text file named .png": (lambda d: written(d / "notes.png", b"hello, not a picture"), "not an image"),
    "20000x20000 PNG": (lambda d: png_header_only(d / "bomb.png", 20_000, 20_000), "refused"),
    "16-bit greyscale PNG": (lambda d: saved(d / "g16.png", Image.fromarray(np.full((40, 30), 9e3, np.uint16))), None),
    "RGBA PNG": (lambda d: saved(d / "rgba.png", Image.new("RGBA", (70, 70), (255, 0, 0, 128))), None),
    "CMYK JPEG": (lambda d: saved(d / "cmyk.jpg", Image.new("CMYK", (80, 64), (0, 255, 255, 0)), format="JPEG"), None),
    "1x1 image": (lambda d: saved(d / "dot.png", Image.new("RGB", (1, 1), (0, 0, 255))), None),
    "palette PNG": (lambda d: saved(d / "palette.png", Image.new("P", (300, 200))), None),
}
