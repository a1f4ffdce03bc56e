"""MaskGIT (Chang et al., 2022), the image loss and decoder of the paper's section 5.

One small pure function per idea: the cosine mask schedule, masking a batch of codes for
training, the loss on masked positions, classifier-free guidance in the paper's form (section
3.1), and parallel decoding with confidence-based re-masking. The decoder only asks for a
``predict(tokens) -> logits`` function, so the caller decides what runs per iteration (a GATS
session evaluates the image step without committing it; the prompt is never re-run).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor


def cosine_schedule(ratio: Tensor | float) -> Tensor:
    """Fraction of tokens still masked at progress ``ratio`` in [0, 1]: cos(pi / 2 * ratio)."""
    return torch.cos(math.pi / 2 * torch.as_tensor(ratio, dtype=torch.float32))


def mask_tokens(codes: Tensor, mask_id: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """Mask each sample of ``codes`` [B, N] at a ratio drawn from the cosine schedule.

    Per sample r ~ U(0, 1), ceil(cos(pi / 2 r) N) positions (at least 1) are replaced by
    ``mask_id``. Returns (inputs [B, N], mask [B, N] bool, True where masked).
    """
    b, n = codes.shape
    ratio = torch.rand(b, generator=generator, device=codes.device)
    count = (cosine_schedule(ratio).to(codes.device) * n).ceil().clamp(1, n)
    scores = torch.rand(b, n, generator=generator, device=codes.device)
    rank = scores.argsort(dim=1).argsort(dim=1)  # a random permutation per sample
    mask = rank < count[:, None]
    return codes.masked_fill(mask, mask_id), mask


def maskgit_loss(
    logits: Tensor, targets: Tensor, mask: Tensor, reduction: str = "mean", weight: Tensor | None = None
) -> Tensor:
    """Cross-entropy over masked positions only: logits [B, N, V], targets and mask [B, N].
    ``reduction="sum"`` gives the sum over them (data-parallel training divides it by the global
    count, :func:`gats_mm.train.distributed.share`). ``weight`` [V]: each position's term is
    scaled by its target code's weight, and the mean is over the weights' sum
    (:func:`masked_weight`), as in ``F.cross_entropy``."""
    if not mask.any():
        raise ValueError("maskgit_loss needs at least one masked position")
    return F.cross_entropy(logits[mask], targets[mask], weight=weight, reduction=reduction)


def masked_weight(targets: Tensor, mask: Tensor, weight: Tensor | None = None) -> Tensor:
    """What ``maskgit_loss(..., reduction="sum", weight=weight)`` is a sum over: the masked
    positions' count, or their target codes' weights summed."""
    return mask.sum() if weight is None else weight[targets[mask]].sum()


def guided_logits(conditional: Tensor, unconditional: Tensor, guidance: float) -> Tensor:
    """Classifier-free guidance as the paper writes it (section 3.1): l_c + lambda (l_c - l_u).
    ``guidance`` = 0 is the plain conditional model."""
    return conditional + guidance * (conditional - unconditional)


@torch.no_grad()
def decode(
    predict: Callable[[Tensor], Tensor],
    batch_size: int,
    length: int,
    mask_id: int,
    iterations: int = 8,
    choice_temperature: float = 4.5,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    on_iteration: Callable[[Tensor], None] | None = None,
    temperature: float = 1.0,
) -> Tensor:
    """Parallel decoding: start fully masked; each iteration samples every masked token from
    ``predict(tokens)`` ([B, N] -> logits [B, N, V]), keeps the most confident samples and
    re-masks the rest so that cos(pi / 2 (t + 1) / T) of the tokens stay masked. Confidence is
    the sampled token's log-probability plus Gumbel noise scaled by ``choice_temperature``
    * (1 - (t + 1) / T), annealed to zero. ``on_iteration``, if given, sees the codes after each
    iteration (``mask_id`` where still masked). ``temperature`` divides the logits before
    sampling (and confidence is read from the tempered distribution); 0 takes the likeliest token.
    Returns codes long [B, N], none masked.
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if temperature < 0:
        raise ValueError(f"temperature must be >= 0, got {temperature}")
    tokens = torch.full((batch_size, length), mask_id, dtype=torch.long, device=device)
    for t in range(iterations):
        masked = tokens == mask_id
        logits = predict(tokens).float()
        if logits.shape[:2] != (batch_size, length):
            raise ValueError(f"predict returned logits {tuple(logits.shape)}, expected [{batch_size}, {length}, V]")
        if logits.shape[-1] > mask_id:  # a vocabulary that holds [MASK] must never sample it
            logits[..., mask_id] = float("-inf")
        if temperature == 0:
            log_probs = logits.log_softmax(-1)
            sampled = log_probs.argmax(-1)
        else:
            log_probs = (logits / temperature).log_softmax(-1)
            sampled = torch.multinomial(log_probs.exp().flatten(0, 1), 1, generator=generator)
            sampled = sampled.view(batch_size, length)
        sampled = torch.where(masked, sampled, tokens)
        confidence = log_probs.gather(-1, sampled[..., None])[..., 0]
        still = math.floor(length * float(cosine_schedule((t + 1) / iterations)))
        if still == 0:
            if on_iteration is not None:
                on_iteration(sampled)
            return sampled
        uniform = torch.rand(batch_size, length, generator=generator, device=tokens.device).clamp(1e-20, 1)
        gumbel = -torch.log(-torch.log(uniform))
        confidence = confidence + choice_temperature * (1 - (t + 1) / iterations) * gumbel
        confidence = confidence.masked_fill(~masked, float("inf"))  # decided tokens stay decided
        # Re-mask the `still` least confident, but never more than were masked before minus one.
        still = min(still, int(masked.sum(1).min()) - 1)
        remask = confidence.argsort(dim=1)[:, : max(still, 0)]
        tokens = sampled.scatter(1, remask, mask_id)
        if on_iteration is not None:
            on_iteration(tokens)
    return tokens
