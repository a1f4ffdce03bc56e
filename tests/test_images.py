import numpy as np
import pytest
from helpers import USER_FILES, saved
from PIL import Image

from gats_mm.images import ImageError, load_image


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
