"""How well the VQ tokenizer keeps what matters: PSNR says little about
blocks covering a few percent of an image, so the scene detector reads each held-out render and
its reconstruction, and we count the blocks it reads the same way in both. And a generated or
saved image is a reconstruction, not a render: ``round_trip_codes`` asks whether encoding a
reconstruction gives back the codes it was decoded from, which a captioner that read only
renders' codes needs (``gats_mm.models.vq``, merged codes)."""

from __future__ import annotations

import numpy as np
import torch

from gats_mm.models.vq import VQTokenizer, psnr
from gats_mm.world.detector import detect, match_blocks
from gats_mm.world.scene import render
from gats_mm.world.splits import split_scene


def evaluate_vq(tokenizer: VQTokenizer, n: int, seed: int = 0, batch_size: int = 100) -> dict:
    """Reconstruct ``n`` held-out test-split renders (seed ``seed``) through the codes.

    Returns psnr_db (mean over images), codebook_usage (distinct codes used / codebook size),
    detector_agreement_color_cell and detector_agreement_shape (over the blocks the detector
    finds in the originals: the fraction it finds again in the reconstruction, paired by
    ``detector.match_blocks`` (same colour, centre within BLOCK_RADIUS), in the same cell, and
    in the same cell with the same shape), round_trip_codes (the fraction of codes that encoding
    the uint8 reconstruction gives back), n, blocks, seed.
    """
    if n < 1:
        raise ValueError("--n must be >= 1")
    size = tokenizer.config.image_size
    used = torch.zeros(tokenizer.config.codebook_size, dtype=torch.bool)
    psnrs, blocks, same_cell, same_shape, kept = [], 0, 0, 0, 0
    for start in range(0, n, batch_size):
        originals = np.stack(
            [render(split_scene("test", seed, i), size) for i in range(start, min(n, start + batch_size))]
        )
        codes = tokenizer.encode(torch.from_numpy(originals))
        used[codes.flatten()] = True
        decoded = tokenizer.decode(codes)
        psnrs.append(psnr(decoded, VQTokenizer.to_float(torch.from_numpy(originals))))
        reconstructions = VQTokenizer.to_uint8(decoded)
        kept += int((tokenizer.encode(reconstructions) == codes).sum())
        for original, reconstruction in zip(originals, reconstructions.numpy(), strict=True):
            for block, read in match_blocks(detect(original), detect(reconstruction)):
                blocks += 1
                if read is not None and read.cell == block.cell:
                    same_cell += 1
                    same_shape += read.shape == block.shape
    return {
        "psnr_db": torch.cat(psnrs).mean().item(),
        "codebook_usage": used.float().mean().item(),
        "detector_agreement_color_cell": same_cell / max(blocks, 1),
        "detector_agreement_shape": same_shape / max(blocks, 1),
        "round_trip_codes": kept / (n * tokenizer.config.grid**2),
        "n": n,
        "blocks": blocks,
        "seed": seed,
    }
