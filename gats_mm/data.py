"""Bring your own data: image-caption folders for every training stage (``gats-mm data import``).

``import_captions`` reads JSON lines of ``{"file": ..., "caption": ...}`` (files relative to an
image folder), or a HuggingFace ``imagefolder`` layout's ``metadata.jsonl`` (``{"file_name": ...,
"text": ...}``, the caption under any key ``caption_column`` names), converts and resizes each
image as ``gats-mm caption`` does (:func:`gats_mm.images.load_image`: any PNG or JPEG,
centre-cropped, Lanczos-resized), and writes
a dataset folder with the world's layout: ``dataset.json``, then per shard k ``images-k.npy``
(uint8 [n, size, size, 3]) and ``captions-k.json`` (the n captions), each written atomically.
Broken rows (not JSON, no file or caption, a missing or unreadable image, an empty caption or
one longer than the models' text window) are skipped and reported: a count per reason, and every
skipped row with its line number and reason in ``skipped.jsonl``. A seeded shuffle puts the rows
in order and the last ``heldout`` fraction of them is held out (never trained on; ``gats-mm eval
caption --data``).

:func:`load` reads either kind of folder: ``(images, descriptions)``, where a description is a
:class:`gats_mm.world.description.Scene` for a world build and a caption string for an import.
:func:`describe` turns a description into training text: a fresh grammar caption of a scene, the
fixed caption of an imported image.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gats_mm.images import ImageError, load_image
from gats_mm.models.text import load_tokenizer, normalise, tokenize
from gats_mm.world import dataset
from gats_mm.world.description import Scene
from gats_mm.world.language import caption

SOURCE = "import"  # dataset.json "source" of an imported folder
MAX_CAPTION_TOKENS = 64  # the models' text window (N_text of the ViT's and the bimodal GATS)
PARTS = ("train", "heldout", "all")


def import_captions(
    images: str | Path,
    captions: str | Path,
    out: str | Path,
    size: int = 64,
    heldout: float = 0.1,
    seed: int = 0,
    shard_size: int = 1000,
    progress: bool = True,
    caption_column: str | None = None,
) -> dict:
    """Import the rows of ``captions`` (JSON lines) whose ``file`` lies under ``images`` into the
    dataset folder ``out`` (see the module docstring). Returns the report: rows read, imported,
    held out, and skipped per reason. ``caption_column``: the caption's key in each row (default
    ``caption``, else ``text``); the file's key is ``file`` or ``file_name``."""
    images, captions, out = Path(images), Path(captions), Path(out)
    if not images.is_dir():
        raise ValueError(f"{images}: no such image folder")
    if not captions.is_file():
        raise ValueError(f"{captions}: no such captions file")
    if not 0 <= heldout < 1:
        raise ValueError(f"--heldout must lie in [0, 1), got {heldout}")
    if (out / dataset.MANIFEST).exists():
        raise ValueError(f"{out} already holds a dataset; choose another --out")
    lines = captions.read_text(encoding="utf-8", errors="replace").splitlines()
    tokenizer = load_tokenizer()
    kept, skipped = [], []
    for number, line in enumerate(tqdm(lines, desc="import", unit="row", disable=not progress), start=1):
        if not line.strip():
            continue
        row, reason = _read_row(line, images, size, tokenizer, caption_column)
        if reason is None:
            kept.append(row)
        else:
            skipped.append({"line": number, "reason": reason})
    if not kept:
        raise ValueError(f"{captions}: no usable row among {len(lines)} lines ({_counts(skipped)})")
    order = np.random.default_rng(seed).permutation(len(kept))
    kept = [kept[i] for i in order]
    n_heldout = round(heldout * len(kept))
    out.mkdir(parents=True, exist_ok=True)
    for k, start in enumerate(range(0, len(kept), shard_size)):
        shard = kept[start : start + shard_size]
        dataset.write_atomic(out / f"captions-{k:05d}.json", json.dumps([c for _, c in shard]).encode())
        dataset.save_array_atomic(out / f"images-{k:05d}.npy", np.stack([image for image, _ in shard]))
    dataset.write_atomic(out / "skipped.jsonl", "".join(json.dumps(s) + "\n" for s in skipped).encode())
    manifest = {
        "source": SOURCE,
        "images": len(kept),
        "heldout": n_heldout,
        "size": size,
        "shard_size": shard_size,
        "seed": seed,
    }
    dataset.write_atomic(out / dataset.MANIFEST, json.dumps(manifest, indent=2).encode())  # last: marks it whole
    return {"rows": len(kept) + len(skipped), "imported": len(kept), "heldout": n_heldout, "skipped": _counts(skipped)}


def _read_row(
    line: str, images: Path, size: int, tokenizer, caption_column: str | None = None
) -> tuple[tuple[np.ndarray, str] | None, str | None]:
    """(image, caption) of one JSON line, or the reason it is skipped."""
    try:
        row = json.loads(line)
    except json.JSONDecodeError:
        return None, "not a JSON object"
    if not isinstance(row, dict):
        return None, "not a JSON object"
    file = row.get("file", row.get("file_name"))
    column = caption_column or ("caption" if "caption" in row else "text")
    if not isinstance(file, str) or column not in row:
        return None, f'no "file" (or "file_name") or "{column}"'
    text = row[column]
    if not isinstance(text, str) or not normalise(text):
        return None, "empty caption"
    if tokenize([text], tokenizer)[0].shape[1] > MAX_CAPTION_TOKENS:
        return None, f"caption longer than {MAX_CAPTION_TOKENS} tokens"
    path = images / file
    if not path.is_file():
        return None, "missing file"
    try:
        return (load_image(path, size), text), None
    except ImageError:
        return None, "unreadable image"


def _counts(skipped: list[dict]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for s in skipped:
        counts[s["reason"]] = counts.get(s["reason"], 0) + 1
    return counts


def is_import(directory: str | Path) -> bool:
    manifest = Path(directory) / dataset.MANIFEST
    return manifest.is_file() and json.loads(manifest.read_text()).get("source") == SOURCE


def load(directory: str | Path, part: str = "train") -> tuple[np.ndarray, list[Scene] | list[str]]:
    """Images (uint8 [N, H, W, 3]) and descriptions of a dataset folder.

    part: ``"train"`` (an import's rows that are not held out), ``"heldout"`` (its held-out
    rows) or ``"all"``. A world build is one split throughout, so every part is all of it."""
    if part not in PARTS:
        raise ValueError(f"part must be one of {PARTS}, got {part!r}")
    if not is_import(directory):
        return dataset.load(directory)
    directory = Path(directory)
    manifest = json.loads((directory / dataset.MANIFEST).read_text())
    shards = range(-(-manifest["images"] // manifest["shard_size"]))
    images = np.concatenate([np.load(directory / f"images-{k:05d}.npy") for k in shards])
    texts = [t for k in shards for t in json.loads((directory / f"captions-{k:05d}.json").read_text())]
    if len(images) != manifest["images"] or len(texts) != manifest["images"]:
        raise ValueError(f"{directory}: holds {len(images)} images and {len(texts)} captions, not {manifest['images']}")
    split = manifest["images"] - manifest["heldout"]
    chosen = {"train": slice(0, split), "heldout": slice(split, None), "all": slice(None)}[part]
    if part == "heldout" and not manifest["heldout"]:
        raise ValueError(f"{directory}: nothing held out (imported with --heldout 0)")
    return images[chosen], texts[chosen]


def describe(description: Scene | str, rng: np.random.Generator) -> str:
    """Training text of an image: a fresh grammar caption of a scene (template and synonyms drawn
    from ``rng``), or an imported image's own caption."""
    return description if isinstance(description, str) else caption(description, rng)
