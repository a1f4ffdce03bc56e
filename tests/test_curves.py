import json

import pytest

from gats_mm.cli import main
from gats_mm.train.curves import plot, read_log, swap_ratio


def write_log(path, records):
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def test_logs_read_back_and_plot(tmp_path):
    a = write_log(tmp_path / "a.jsonl", [{"step": s, "val_loss": 6 - s / 100} for s in (50, 100, 150)])
    b = write_log(tmp_path / "b.jsonl", [{"step": s, "val_loss": 5 - s / 100, "loss": 5.0} for s in (50, 100)])
    assert [r["step"] for r in read_log(a)] == [50, 100, 150]
    out = plot([("a", read_log(a)), ("b", read_log(b))], ["val_loss"], tmp_path / "plots" / "curves.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no 'loss' values"):
        plot([("a", read_log(a))], ["loss"], tmp_path / "x.png")


def test_broken_log_line_is_named(tmp_path, capsys):
    log = tmp_path / "log.jsonl"
    log.write_text('{"step": 1, "loss": 2}\n{"step": 2, "lo\n')
    with pytest.raises(ValueError, match=r"log\.jsonl:2"):
        read_log(log)
    assert main(["plot", "--log", f"run={log}", "--key", "loss", "-o", str(tmp_path / "c.png")]) == 2
    assert "log.jsonl:2" in capsys.readouterr().err


def test_swap_ratio_and_figure(tmp_path, capsys):
    """Figure 9's number: first bimodal step at or below the ViT's final MaskGIT loss, over the
    ViT's steps; None when the bimodal run never gets there."""
    vit = [{"step": s, "val_loss": 3 - s / 1000} for s in range(100, 1001, 100)]  # final 2.0 at 1000
    bimodal = [{"step": s, "val_loss": 2.3 - s / 500, "val_caption_loss": 1.0} for s in range(50, 301, 50)]
    result = swap_ratio(vit, bimodal)
    assert (result["vit_final"], result["vit_steps"], result["bimodal_steps_to_reach"]) == (2.0, 1000, 150)
    assert result["ratio"] == 0.15
    assert swap_ratio(vit, bimodal[:2])["ratio"] is None
    paths = [write_log(tmp_path / f"{n}.jsonl", r) for n, r in (("vit", vit), ("bimodal", bimodal))]
    out = tmp_path / "swap.png"
    assert main(["swap", "--vit-log", str(paths[0]), "--bimodal-log", str(paths[1]), "-o", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["ratio"] == 0.15
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
