import numpy as np
import pytest
from helpers import USER_FILES, saved
from PIL import Image

from gats_mm.images import ImageError, as_model_input, load_image


@pytest.mark.parametrize("case", [name for name, (_, message) in USER_FILES.items() if message])
def test_what_is_not_an_image_is_named(tmp_path, case):
    make, message = USER_FILES[case]
    path = make(tmp_path)
    with pytest.raises(ImageError, match=message) as error:
        load_image(path)
    assert str(path) in str(error.value) and "\n" not in str(error.value)


@pytest.mark.parametrize("case", [name for name, (_, message) in USER_FILES.items() if not message])
def test_any_mode_and_size_becomes_the_model_input(tmp_path, case):
    pixels = load_image(USER_FILES[case][0](tmp_path), size=64)
    assert pixels.shape == (64, 64, 3) and pixels.dtype == np.uint8


def test_conversions_keep_the_colours(tmp_path):
    grey16 = load_image(saved(tmp_path / "g.png", Image.fromarray(np.full((8, 8), 65535, np.uint16))), size=8)
    assert (grey16 == 255).all()
    half_red = load_image(saved(tmp_path / "a.png", Image.new("RGBA", (8, 8), (255, 0, 0, 0))), size=8)
    assert (half_red == 255).all()  # fully transparent over white
    wide = Image.new("RGB", (30, 10), (0, 0, 0))
    wide.paste((0, 255, 0), (10, 0, 20, 10))  # the centre square is green
    assert (load_image(saved(tmp_path / "w.png", wide), size=10)[..., 1] == 255).all()


def test_the_exif_orientation_is_applied(tmp_path):
    stored = np.zeros((10, 20, 3), np.uint8)
    stored[:, :10] = (255, 0, 0)  # left half red as stored; a 90-degree turn puts it on top or bottom
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 clockwise to view", as phones write portrait photos
    path = tmp_path / "phone.jpg"
    Image.fromarray(stored).save(path, format="JPEG", exif=exif.tobytes(), quality=95)
    upright = load_image(path, size=10)  # the centre 10 x 10 of the 10 x 20 portrait: red on top
    assert upright[:3, :, 0].min() > 200 and upright[-3:, :, 0].max() < 50
    stored_centre = np.asarray(Image.open(path).convert("RGB"))[:, 5:15]  # as stored: red on the left
    assert stored_centre[:, :3, 0].min() > 200 and stored_centre[:, -3:, 0].max() < 50


def test_images_in_memory_are_converted_as_files_are(tmp_path):
    rgba = Image.new("RGBA", (8, 8), (255, 0, 0, 0))
    assert (as_model_input(rgba, 8) == load_image(saved(tmp_path / "a.png", rgba), 8)).all()
    floats = np.full((8, 8, 3), 0.5)
    assert (as_model_input(floats, 8) == 128).all()
    assert as_model_input(np.zeros((5, 7), np.uint8), 4).shape == (4, 4, 3)
    for bad, message in ((np.zeros((4, 4, 2), np.uint8), "shape"), (np.full((4, 4), 2.0), r"\[0, 1\]"),
                         (np.zeros((4, 4), np.int64), "uint8")):  # fmt: skip
        with pytest.raises(ImageError, match=message):
            as_model_input(bad)
