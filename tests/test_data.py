"""Bring your own data (gats_mm.data, `gats-mm data import`): broken rows reported and skipped,
and the whole pipeline (vq, lm, vit, bimodal, eval caption) on 50 generated images."""

import json

import numpy as np
import pytest
from PIL import Image, ImageDraw

from gats_mm.cli import main
from gats_mm.data import describe, import_captions, load

COLOURS = {"red": (220, 30, 30), "green": (30, 170, 40), "blue": (30, 60, 230)}
PLACES = {"left": 20, "middle": 48, "right": 76}


def user_images(folder, n=50):
    """n pictures of one coloured disc at one of three places, of assorted sizes, modes and
    formats, with their captions; returns the JSON lines."""
    folder.mkdir()
    rows = []
    for i in range(n):
        colour, place = list(COLOURS)[i % 3], list(PLACES)[(i // 3) % 3]
        image = Image.new("RGB", (96, 96), (128, 128, 128))
        x = PLACES[place]
        y = 30 + i % 37  # every picture its own
        ImageDraw.Draw(image).ellipse((x - 14, y - 14, x + 14, y + 14), fill=COLOURS[colour])
        name = f"{i:03d}.{'jpg' if i % 5 == 0 else 'png'}"
        (image.convert("RGBA") if i % 5 == 1 else image).save(folder / name)
        rows.append({"file": name, "caption": f"A {colour} disc on the {place}."})
    return rows


def write_lines(path, rows):
    path.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in rows))


@pytest.fixture
def captions(tmp_path):
    rows = user_images(tmp_path / "pictures")
    (tmp_path / "pictures" / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    broken = [
        {"file": "gone.png", "caption": "A red disc on the left."},
        {"file": "broken.png", "caption": "A red disc on the left."},
        {"file": "001.png", "caption": "   "},
        "{not json",
        {"caption": "no file"},
    ]
    write_lines(tmp_path / "captions.jsonl", rows[:20] + broken + rows[20:])
    return tmp_path / "captions.jsonl"


def test_import_reports_and_skips_every_broken_row(captions, tmp_path, capsys):
    assert main(["data", "import", "--images", str(tmp_path / "pictures"), "--captions", str(captions),
                 "--out", str(tmp_path / "data"), "--heldout", "0.1"]) == 0  # fmt: skip
    err = capsys.readouterr().err
    assert "skipped 5 broken rows" in err and "1 missing file" in err and "1 unreadable image" in err
    assert "1 empty caption" in err and "1 not a JSON object" in err
    skipped = [json.loads(line) for line in (tmp_path / "data" / "skipped.jsonl").read_text().splitlines()]
    assert [s["line"] for s in skipped] == [21, 22, 23, 24, 25]
    images, texts = load(tmp_path / "data", "train")
    held_images, held_texts = load(tmp_path / "data", "heldout")
    assert images.shape == (45, 64, 64, 3) and images.dtype == np.uint8 and held_images.shape == (5, 64, 64, 3)
    wanted = {json.loads(line)["caption"] for line in captions.read_text().splitlines()[:20]}
    assert set(texts + held_texts) >= wanted
    assert not {a.tobytes() for a in images} & {a.tobytes() for a in held_images}  # held out: other pictures
    assert describe(texts[0], np.random.default_rng(0)) == texts[0]
    # same rows, same seed: the same folder; an existing folder is never overwritten
    again = import_captions(tmp_path / "pictures", captions, tmp_path / "again", progress=False)
    assert again["imported"] == 50 and load(tmp_path / "again", "all")[1] == texts + held_texts
    assert main(["data", "import", "--images", str(tmp_path / "pictures"), "--captions", str(captions),
                 "--out", str(tmp_path / "data")]) == 2  # fmt: skip
    assert "already holds a dataset" in capsys.readouterr().err


def test_import_refuses_a_file_of_no_usable_row(tmp_path, capsys):
    (tmp_path / "pictures").mkdir()
    write_lines(tmp_path / "captions.jsonl", [{"file": "gone.png", "caption": "x"}])
    assert main(["data", "import", "--images", str(tmp_path / "pictures"), "--captions",
                 str(tmp_path / "captions.jsonl"), "--out", str(tmp_path / "data")]) == 2  # fmt: skip
    assert "no usable row" in capsys.readouterr().err and not (tmp_path / "data").exists()


def test_the_whole_pipeline_runs_on_a_users_own_data(captions, tmp_path, capsys):
    data, runs = str(tmp_path / "data"), tmp_path / "runs"
    assert main(["data", "import", "--images", str(tmp_path / "pictures"), "--captions", str(captions),
                 "--out", data]) == 0  # fmt: skip
    vq, lm, vit, bimodal = (str(runs / name) for name in ("vq", "lm", "vit", "bimodal"))
    common = ["--steps", "2", "--seed", "0"]
    assert main(["train", "vq", "--data", data, "--out", vq, "--log", str(runs / "vq.jsonl"), *common]) == 0
    capsys.readouterr()
    assert main(["train", "lm", "--data", data, "--out", lm, "--log", str(runs / "lm.jsonl"), *common]) == 0
    lm_result = json.loads(capsys.readouterr().out)
    assert lm_result["texts"] == 45 and lm_result["held_out_texts"] == 5 and "test_perplexity" not in lm_result
    small = ["--batch-size", "4", "--gats-width", "16", "--gats-depth", "1"]
    assert main(["train", "vit", "--data", data, "--val-data", data, "--vq", vq, "--lm", lm, "--out", vit,
                 "--log", str(runs / "vit.jsonl"), "--width", "32", "--depth", "2", *small, *common]) == 0  # fmt: skip
    assert main(["train", "bimodal", "--data", data, "--val-data", data, "--vq", vq, "--vision", vit,
                 "--out", bimodal, "--log", str(runs / "bimodal.jsonl"), *small, *common]) == 0  # fmt: skip
    for stage in ("vit", "bimodal"):
        logged = [json.loads(line) for line in (runs / f"{stage}.jsonl").read_text().splitlines()]
        assert np.isfinite(logged[-1]["val_loss"])
    capsys.readouterr()
    assert main(["eval", "caption", "--checkpoint", bimodal, "--vq", vq, "--data", data, "--n", "5"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["n"] == 5 and 0 <= result["exact"] <= 1 and 0 <= result["lm_alone_exact"] <= 1
    assert len(result["examples"]) == 5


def test_import_reads_the_huggingface_imagefolder_layout(tmp_path):
    rows = user_images(tmp_path / "pictures", n=6)
    metadata = [{"file_name": r["file"], "description": r["caption"]} for r in rows]
    write_lines(tmp_path / "pictures" / "metadata.jsonl", metadata)
    report = import_captions(tmp_path / "pictures", tmp_path / "pictures" / "metadata.jsonl", tmp_path / "data",
                             heldout=0.0, progress=False, caption_column="description")  # fmt: skip
    assert report["imported"] == 6 and not report["skipped"]
    assert sorted(load(tmp_path / "data", "all")[1]) == sorted(r["caption"] for r in rows)
    write_lines(tmp_path / "text.jsonl", [{"file_name": r["file"], "text": r["caption"]} for r in rows])
    assert (
        import_captions(tmp_path / "pictures", tmp_path / "text.jsonl", tmp_path / "t", progress=False)["imported"] == 6
    )
    with pytest.raises(ValueError, match=r'no usable row.*no "file" \(or "file_name"\) or "text"'):
        import_captions(tmp_path / "pictures", tmp_path / "pictures" / "metadata.jsonl", tmp_path / "w", progress=False)
