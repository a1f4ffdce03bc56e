"""Reading a user's image file into the models' input: uint8 [size, size, 3].

Any PNG or JPEG Pillow reads, of any size and mode, is accepted: an EXIF orientation tag is
applied (a phone's portrait photo is read upright, as viewers show it), 16-bit and float
greyscale are rescaled to 8 bits, palette, greyscale and CMYK are converted to RGB, transparency is composited
over white, a non-square image is centre-cropped to a square, and the square is resized (Lanczos)
to ``size``. What cannot be an image gets an ``ImageError`` naming the file and the problem: a
missing path, a folder, an empty, truncated or non-image file, or one of more than
``MAX_PIXELS`` pixels (refused from its header, before any pixel is decoded).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

MAX_PIXELS = 40_000_000  # e.g. 6300 x 6300; a 20000 x 20000 "decompression bomb" is refused


class ImageError(ValueError):
    """A file that cannot be read as an image."""


def load_image(path: str | Path, size: int = 64) -> np.ndarray:
    """The image at ``path`` as uint8 [size, size, 3] (see the module docstring)."""
    path = Path(path)
    if not path.exists():
        raise ImageError(f"{path}: no such file")
    if not path.is_file():
        raise ImageError(f"{path}: not a file")
    if path.stat().st_size == 0:
        raise ImageError(f"{path}: empty file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(path) as image:
                width, height = image.size
                if width * height > MAX_PIXELS:
                    raise ImageError(f"{path}: {width}x{height} is more than {MAX_PIXELS} pixels; refused")
                image.load()
                rgb = _to_rgb(ImageOps.exif_transpose(image))
    except ImageError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):
        raise ImageError(f"{path}: more than {MAX_PIXELS} pixels (a decompression bomb?); refused") from None
    except UnidentifiedImageError:
        raise ImageError(f"{path}: not an image Pillow can read (PNG or JPEG expected)") from None
    except (OSError, SyntaxError, ValueError) as error:
        raise ImageError(f"{path}: broken image file ({error})") from None
    return _square(rgb, size)


def as_model_input(image: Image.Image | np.ndarray, size: int = 64) -> np.ndarray:
    """An image already in memory as uint8 [size, size, 3], converted as a file is (see the module
    docstring): a PIL image of any mode, or an array [H, W] or [H, W, 1 | 3 | 4] of uint8, or of
    floats in [0, 1]."""
    if isinstance(image, Image.Image):
        return _square(_to_rgb(ImageOps.exif_transpose(image)), size)
    array = np.asarray(image)
    if array.ndim == 3 and array.shape[-1] == 1:
        array = array[..., 0]
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[-1] not in (3, 4)) or 0 in array.shape:
        raise ImageError(f"an image array must be [H, W] or [H, W, 1, 3 or 4]; got shape {list(array.shape)}")
    if array.dtype.kind == "f":
        if not np.isfinite(array).all() or array.min() < 0 or array.max() > 1:
            raise ImageError("a float image array must hold values in [0, 1]")
        array = np.round(array * 255.0)
    elif array.dtype != np.uint8:
        raise ImageError(f"an image array must be uint8 or float in [0, 1]; got {array.dtype}")
    return _square(_to_rgb(Image.fromarray(array.astype(np.uint8))), size)


def _to_rgb(image: Image.Image) -> Image.Image:
    if image.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        values = np.asarray(image, dtype=np.float64)
        top = 65535.0 if image.mode.startswith("I;16") else max(float(values.max()), 1.0)
        grey = np.clip(values / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return Image.fromarray(grey).convert("RGB")
    if image.mode in ("RGBA", "LA", "PA") or (image.mode == "P" and "transparency" in image.info):
        rgba = image.convert("RGBA")
        white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        return Image.alpha_composite(white, rgba).convert("RGB")
    return image.convert("RGB")


def _square(image: Image.Image, size: int) -> np.ndarray:
    width, height = image.size
    side = min(width, height)
    left, top = (width - side) // 2, (height - side) // 2
    image = image.crop((left, top, left + side, top + side))
    if side != size:
        image = image.resize((size, size), Image.Resampling.LANCZOS)
    return np.asarray(image, dtype=np.uint8).copy()
