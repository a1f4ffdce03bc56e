"""The VQ image tokenizer: 64 x 64 RGB renders <-> a grid of discrete codes.

The paper's image model works on Parti's VQ tokens (section 5); we train our own small
convolutional VQ autoencoder on renders of the tabletop world. The quantiser is
``vector_quantize_pytorch.VectorQuantize`` with EMA codebook updates, k-means (data-dependent)
initialisation and dead-code restart, the three things that keep a codebook alive.

Images go in as uint8 [B, H, W, 3] (what renders and PNGs are) or float [B, 3, H, W] in [0, 1];
codes are long [B, h, w] with h = H / 2**downsample.

Merged codes (:func:`merge_codes`): the codebook ends up with groups of vectors that lie within a
hair of each other (the table's grey takes a group of them); they decode alike, but an image and
its own reconstruction, a few grey levels apart, fall on different members of a group, and a
model that read only renders' codes has never seen the others. A merged tokenizer's ``encode``
returns, for every code of a group, the one its training renders take most, so that decoding and
encoding again gives back the codes (``round_trip_codes`` of ``gats-mm eval vq``).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from vector_quantize_pytorch import VectorQuantize

from gats_mm.core.checkpoint import Pretrained
from gats_mm.paths import DEFAULT_VQ


@dataclass(frozen=True)
class VQConfig:
    """image_size: H = W; downsample: number of stride-2 stages (3: 64 -> 8 x 8 codes);
    channels: width after each stage; code_dim: codebook vector width; codebook_size: K;
    decay: EMA decay of the codebook; commitment: weight of the commitment loss;
    dead_code_ratio: codes used less than this fraction of the mean are restarted.
    local: every code depends only on its own patch and a few pixels around it (strided
    convolutions then 1 x 1 ones in the encoder, no residual blocks, and normalisation over
    channels at each position instead of GroupNorm's statistics over the whole image, in encoder
    and decoder). Without it, GroupNorm makes every code depend on the whole image: identical
    grey table patches took 420 different codes, which a generator then has to predict.
    merge_radius: codes whose vectors lie within this distance of one another, directly or through
    a chain, are one code to ``encode`` (0: none; set by :func:`merge_codes`)."""

    image_size: int = 64
    downsample: int = 3
    channels: tuple[int, ...] = (32, 64, 128)
    code_dim: int = 32
    codebook_size: int = 512
    decay: float = 0.95
    commitment: float = 0.25
    dead_code_ratio: float = 0.1
    local: bool = False
    merge_radius: float = 0.0

    @property
    def grid(self) -> int:
        return self.image_size // 2**self.downsample


GRIDS = {  # codes per side of a 64 x 64 image -> configuration
    8: VQConfig(downsample=3, channels=(32, 64, 128)),
    16: VQConfig(downsample=2, channels=(48, 96), local=True),
}


class ChannelNorm(nn.LayerNorm):
    """LayerNorm over the channels of each position of a [B, C, H, W] map (a local norm)."""

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def _norm(channels: int, local: bool) -> nn.Module:
    return ChannelNorm(channels) if local else nn.GroupNorm(8, channels)


class ResBlock(nn.Module):
    def __init__(self, channels: int, local: bool = False):
        super().__init__()
        self.body = nn.Sequential(
            _norm(channels, local), nn.SiLU(), nn.Conv2d(channels, channels, 3, padding=1),
            _norm(channels, local), nn.SiLU(), nn.Conv2d(channels, channels, 3, padding=1),
        )  # fmt: skip

    def forward(self, x: Tensor) -> Tensor:
        return x + self.body(x)


class VQTokenizer(Pretrained, nn.Module):
    """Encoder (stride-2 convolutions + residual blocks) -> VectorQuantize -> mirrored decoder."""

    kind = "vq"

    def __init__(self, config: VQConfig | None = None):
        super().__init__()
        config = config or VQConfig()
        if len(config.channels) != config.downsample:
            raise ValueError(f"need one channel width per downsampling stage, got {config.channels}")
        self.config = config
        widths = (3, *config.channels)
        # Convolutions at the higher resolutions cost most on a CPU: the first encoder stage and
        # the last decoder stage are a single strided (transposed) convolution each.
        local = config.local
        encoder: list[nn.Module] = []
        for stage, (cin, cout) in enumerate(itertools.pairwise(widths)):
            encoder.append(nn.Conv2d(cin, cout, 4, stride=2, padding=1))
            if local:
                encoder.append(nn.SiLU())
            elif stage:
                encoder.append(ResBlock(cout))
        top = widths[-1]
        head = [nn.Conv2d(top, top, 1), ChannelNorm(top)] if local else [nn.GroupNorm(8, top)]
        self.encoder = nn.Sequential(*encoder, *head, nn.SiLU(), nn.Conv2d(top, config.code_dim, 1))
        decoder: list[nn.Module] = [nn.Conv2d(config.code_dim, top, 3, padding=1)]
        for cin, cout in itertools.pairwise(widths[::-1]):
            last = cout == 3
            decoder += [_norm(cin, local), nn.SiLU()] if last else [ResBlock(cin, local)]
            decoder.append(nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=1))
        self.decoder = nn.Sequential(*decoder)
        self.quantizer = VectorQuantize(
            dim=config.code_dim,
            codebook_size=config.codebook_size,
            decay=config.decay,
            commitment_weight=config.commitment,
            kmeans_init=True,
            kmeans_iters=10,
            dead_code_threshold_ratio=config.dead_code_ratio,
            accept_image_fmap=True,
        )
        # code -> the code ``encode`` returns for it; saved only once codes are merged, so that
        # an unmerged checkpoint holds just the autoencoder.
        self.register_buffer("canonical", torch.arange(config.codebook_size), persistent=config.merge_radius > 0)

    @staticmethod
    def to_float(images: Tensor) -> Tensor:
        """uint8 [B, H, W, 3] -> float [B, 3, H, W] in [0, 1]; float input passes through."""
        if images.dtype == torch.uint8:
            return images.permute(0, 3, 1, 2).float() / 255.0
        return images

    @staticmethod
    def to_uint8(images: Tensor) -> Tensor:
        """float [B, 3, H, W] -> uint8 [B, H, W, 3], clamped and rounded."""
        return (images.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1)

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """images [B, H, W, 3] uint8 or [B, 3, H, W] float -> (reconstruction [B, 3, H, W] float,
        codes [B, h, w], commitment loss scalar)."""
        x = self.to_float(images)
        self._check(x)
        quantized, codes, commit = self.quantizer(self.encoder(x * 2 - 1))
        return self.decoder(quantized) * 0.5 + 0.5, codes, commit.sum()

    @torch.no_grad()
    def encode(self, images: Tensor, merged: bool = True) -> Tensor:
        """images -> codes long [B, h, w] (no codebook update); ``merged=False``: the nearest
        code itself, not its group's (the same for an unmerged tokenizer)."""
        x = self.to_float(images)
        self._check(x)
        was_training = self.training
        self.eval()
        codes = self.quantizer(self.encoder(x * 2 - 1))[1]
        self.train(was_training)
        return self.canonical[codes] if merged else codes

    @torch.no_grad()
    def decode(self, codes: Tensor) -> Tensor:
        """codes long [B, h, w] -> images float [B, 3, H, W] in [0, 1]."""
        if codes.dim() != 3 or codes.is_floating_point():
            raise ValueError(f"codes must be integer [B, h, w], got {codes.dtype} {tuple(codes.shape)}")
        if codes.numel() and (int(codes.min()) < 0 or int(codes.max()) >= self.config.codebook_size):
            raise ValueError(f"codes must lie in [0, {self.config.codebook_size})")
        vectors = self.quantizer.get_output_from_indices(codes)  # [B, D, h, w]
        return (self.decoder(vectors) * 0.5 + 0.5).clamp(0, 1)

    def _check(self, x: Tensor) -> None:
        size = self.config.image_size
        if x.dim() != 4 or x.shape[1:] != (3, size, size):
            raise ValueError(
                f"images must be [B, {size}, {size}, 3] uint8 or [B, 3, {size}, {size}] float, got {tuple(x.shape)}"
            )

    def checkpoint_config(self, directory: Path) -> dict:
        return asdict(self.config)

    @classmethod
    def from_config(cls, config: dict, directory: Path) -> VQTokenizer:
        return cls(VQConfig(**{**config, "channels": tuple(config["channels"])}))

    @classmethod
    def from_pretrained(cls, directory: str | Path = DEFAULT_VQ) -> VQTokenizer:
        """The tokenizer in ``directory`` (default: the shipped one)."""
        return super().from_pretrained(directory)


def code_groups(codebook: Tensor, radius: float) -> Tensor:
    """codebook [K, D] -> long [K]: each code's group, named by its smallest member; two codes
    are in one group when a chain of codes, each within ``radius`` of the next, joins them."""
    near = torch.cdist(codebook, codebook) < radius
    group = torch.arange(len(codebook), device=codebook.device)
    while True:  # every code takes the smallest group of its neighbours until nothing changes
        smaller = torch.minimum(group, torch.where(near, group[None, :], len(codebook)).amin(1))
        if torch.equal(smaller, group):
            return group
        group = smaller


@torch.no_grad()
def code_counts(tokenizer: VQTokenizer, images: Tensor, batch_size: int = 500) -> Tensor:
    """How often each nearest code (unmerged) occurs in uint8 images [N, H, W, 3]: long [K], on
    the CPU; the images are moved to the tokenizer's device a batch at a time."""
    device = tokenizer.canonical.device
    counts = torch.zeros(tokenizer.config.codebook_size, dtype=torch.long)
    for start in range(0, len(images), batch_size):
        codes = tokenizer.encode(images[start : start + batch_size].to(device), merged=False)
        counts += torch.bincount(codes.flatten().cpu(), minlength=len(counts))
    return counts


def merge_codes(tokenizer: VQTokenizer, counts: Tensor, radius: float) -> VQTokenizer:
    """A copy of ``tokenizer`` whose codes are merged at ``radius`` (see the module docstring).

    counts: long [K], :func:`code_counts` of the tokenizer's training renders: each group's code is
    the member they take most often (ties: the smallest). The weights are unchanged; only the map
    from a nearest code to the code ``encode`` returns is new. Merging at 0 undoes a merge.
    """
    if radius < 0:
        raise ValueError(f"the merge radius must be >= 0, got {radius}")
    size = tokenizer.config.codebook_size
    group = code_groups(tokenizer.quantizer.codebook.detach().float().cpu(), radius)
    canonical = torch.arange(size)
    for name in group.unique():
        members = (group == name).nonzero().flatten()
        canonical[members] = members[counts[members].argmax()]  # argmax: the first of equal counts
    merged = VQTokenizer(replace(tokenizer.config, merge_radius=float(radius)))
    state = {name: tensor for name, tensor in tokenizer.state_dict().items() if name != "canonical"}
    merged.load_state_dict(state | ({"canonical": canonical} if radius > 0 else {}))
    return merged.to(tokenizer.canonical.device).train(tokenizer.training)


def reconstruction_loss(
    reconstruction: Tensor,
    target: Tensor,
    block_weight: float = 10.0,
    across: Callable[[Tensor], Tensor] | None = None,
) -> Tensor:
    """Mean squared error with saturated (block) pixels weighted ``block_weight`` times.

    Blocks cover a few percent of a render; unweighted, the autoencoder learns the grey table
    and washes colours out. target: float [B, 3, H, W] in [0, 1].
    ``across``, in data-parallel training, averages the mean pixel weight over the ranks' equal
    shards (:func:`gats_mm.train.distributed.mean`), so that the ranks' mean loss is the global
    batch's and DDP's average of their gradients its gradient.
    """
    saturation = target.amax(1, keepdim=True) - target.amin(1, keepdim=True)
    weight = 1 + (block_weight - 1) * (saturation > 0.2).float()
    normaliser = weight.mean()
    return (weight * (reconstruction - target) ** 2).mean() / (across(normaliser) if across else normaliser)


def psnr(reconstruction: Tensor, target: Tensor) -> Tensor:
    """Per-image PSNR in dB of float images in [0, 1]: [B]."""
    mse = F.mse_loss(reconstruction.clamp(0, 1), target, reduction="none").flatten(1).mean(1)
    return 10 * torch.log10(1 / mse.clamp(min=1e-10))
