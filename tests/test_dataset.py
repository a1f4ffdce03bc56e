import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from gats_mm.world.dataset import build, load

# 100 shards of 4: a render takes about 2 ms here, so a kill at the first poll after the first
# shard lands part way (with 6 shards, all were written before the poll once in CI).
BUILD = [sys.executable, "-m", "gats_mm.cli", "data", "build", "--images", "400", "--shard-size", "4", "--workers", "1"]


def test_build_writes_shards_that_load_back(tmp_path):
    build(tmp_path / "d", images=6, seed=3, shard_size=4, workers=1, progress=False)
    images, scenes = load(tmp_path / "d")
    assert images.shape == (6, 64, 64, 3) and images.dtype == np.uint8 and len(scenes) == 6
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == [
        "dataset.json", "images-00000.npy", "images-00001.npy", "scenes-00000.json", "scenes-00001.json",
    ]  # fmt: skip
    with pytest.raises(ValueError, match="different dataset"):
        build(tmp_path / "d", images=6, seed=4, shard_size=4, workers=1, progress=False)


def test_build_resumes_after_being_killed(tmp_path):
    killed = subprocess.Popen([*BUILD, "--out", str(tmp_path / "a")], stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not (tmp_path / "a" / "images-00000.npy").exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    done = sorted(p.name for p in (tmp_path / "a").glob("images-*.npy"))
    assert 1 <= len(done) < 100, done  # killed part way
    with pytest.raises(ValueError, match="shards missing"):
        load(tmp_path / "a")
    subprocess.run([*BUILD, "--out", str(tmp_path / "a")], check=True, capture_output=True)
    build(tmp_path / "b", images=400, seed=0, shard_size=4, workers=1, progress=False)
    (a, scenes_a), (b, scenes_b) = load(tmp_path / "a"), load(tmp_path / "b")
    assert np.array_equal(a, b) and scenes_a == scenes_b
    assert not list((tmp_path / "a").glob(".*tmp"))


@pytest.mark.parametrize(
    "args, message",
    [
        (["--images", "0"], "--images"),
        (["--images", "5", "--size", "999"], "--size"),
        (["--images", "5", "--max-blocks", "9"], "blocks"),
        (["--images", "5", "--seed", "-1"], "seed"),
    ],
)
def test_bad_arguments_give_a_one_line_error(tmp_path, args, message):
    result = subprocess.run(
        [sys.executable, "-m", "gats_mm.cli", "data", "build", "--out", str(tmp_path / "x"), *args],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and message in result.stderr, result.stderr


def test_no_image_is_rendered_of_the_lm_s_text_split(tmp_path):
    """The text split holds the held-out combinations; paired image-text data must never."""
    with pytest.raises(ValueError, match="not 'text'"):
        build(tmp_path / "x", 4, 0, split="text")
    assert not (tmp_path / "x").exists()
