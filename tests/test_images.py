import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from gats_mm.images import ImageError, load_image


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


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda d: d / "missing.png", "no such file"),
        (lambda d: d, "not a file"),
        (lambda d: written(d / "empty.png", b""), "empty file"),
        (lambda d: written(d / "notes.png", b"hello, not a picture"), "not an image"),
        (lambda d: png_header_only(d / "bomb.png", 20_000, 20_000), "refused"),
    ],
)
def test_what_is_not_an_image_is_named(tmp_path, make, message):
    path = make(tmp_path)
    with pytest.raises(ImageError, match=message) as error:
        load_image(path)
    assert str(path) in str(error.value) and "\n" not in str(error.value)


def test_truncated_png_is_refused(tmp_path):
    rng = np.random.default_rng(0)
    whole = saved(tmp_path / "whole.png", Image.fromarray(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)))
    cut = tmp_path / "cut.png"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    with pytest.raises(ImageError, match="broken image file"):
        load_image(cut)


@pytest.mark.parametrize(
    "image, fmt",
    [
        (Image.fromarray(np.full((40, 30), 40000, np.uint16)), "PNG"),  # 16-bit greyscale
        (Image.new("RGBA", (70, 70), (255, 0, 0, 128)), "PNG"),
        (Image.new("CMYK", (80, 64), (0, 255, 255, 0)), "JPEG"),
        (Image.new("RGB", (1, 1), (0, 0, 255)), "PNG"),
        (Image.new("P", (300, 200)), "PNG"),
    ],
)
def test_any_mode_and_size_becomes_the_model_input(tmp_path, image, fmt):
    path = saved(tmp_path / f"image.{fmt.lower()}", image, format=fmt)
    pixels = load_image(path, size=64)
    assert pixels.shape == (64, 64, 3) and pixels.dtype == np.uint8


def test_conversions_keep_the_colours(tmp_path):
    grey16 = load_image(saved(tmp_path / "g.png", Image.fromarray(np.full((8, 8), 65535, np.uint16))), size=8)
    assert (grey16 == 255).all()
    half_red = load_image(saved(tmp_path / "a.png", Image.new("RGBA", (8, 8), (255, 0, 0, 0))), size=8)
    assert (half_red == 255).all()  # fully transparent over white
    wide = Image.new("RGB", (30, 10), (0, 0, 0))
    wide.paste((0, 255, 0), (10, 0, 20, 10))  # the centre square is green
    assert (load_image(saved(tmp_path / "w.png", wide), size=10)[..., 1] == 255).all()
