"""Where each token of a stream sits in time: steps, padding, segments and positions.

Every token carries an integer *step*, the moment it arrives. Steps are
non-decreasing along a stream. Attention everywhere follows the block-causal rule: a token at
step s sees tokens with step <= s; tokens of one step see each other. Padded tokens (``valid`` is
False) are never seen, never counted, and their steps are ignored.

A stream can be built in pieces (streaming inference): :class:`StreamTail` carries what the next
piece needs to know about everything before it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

_NO_STEP = torch.iinfo(torch.long).min


@dataclass(frozen=True)
class StreamTail:
    """The end of a stream so far, per sample: all ``[B]`` long tensors.

    ``last_step``: step of the last valid token (a very negative number when there is none);
    ``segments``: number of distinct steps seen; ``tokens``: number of valid tokens seen.
    """

    last_step: Tensor
    segments: Tensor
    tokens: Tensor

    @staticmethod
    def empty(batch_size: int, device: torch.device | str | None = None) -> StreamTail:
        zeros = torch.zeros(batch_size, dtype=torch.long, device=device)
        return StreamTail(torch.full_like(zeros, _NO_STEP), zeros, zeros.clone())


@dataclass(frozen=True)
class StreamLayout:
    """The time layout of ``T`` tokens of one stream for a batch of ``B`` samples.

    steps:    [B, T] long, the step of each token.
    valid:    [B, T] bool, False for padding.
    segment:  [B, T] long, index of the token's step among the stream's distinct steps
              (0 for the first step the stream has). Context limits count these: "the last 4
              frames" is ``segment > segment_of_query - 4``.
    position: [B, T] long, index of the token among the stream's valid tokens (rotary positions).
    """

    steps: Tensor
    valid: Tensor
    segment: Tensor
    position: Tensor

    @property
    def shape(self) -> torch.Size:
        return self.steps.shape

    @staticmethod
    def build(
        batch_size: int,
        length: int,
        steps: Tensor | None = None,
        mask: Tensor | None = None,
        *,
        after: StreamTail | None = None,
        device: torch.device | str | None = None,
        name: str = "stream",
    ) -> StreamLayout:
        """Lay out ``length`` tokens that continue the stream ``after`` (or start it).

        steps: [T] or [B, T] integers, default one step per token (plain causal order),
               counting on from ``after``. mask: [B, T] bool, True for real tokens.
        Raises ValueError when steps decrease along the stream or go back before ``after``.
        """
        if device is None and isinstance(steps, Tensor):
            device = steps.device
        tail = after if after is not None else StreamTail.empty(batch_size, device)
        if steps is None:
            start = torch.where(tail.segments > 0, tail.last_step + 1, torch.zeros_like(tail.last_step))
            steps = start[:, None] + torch.arange(length, device=device)
        steps = torch.as_tensor(steps, device=device).long()
        if steps.dim() == 1:
            steps = steps.expand(batch_size, -1)
        if steps.shape != (batch_size, length):
            raise ValueError(
                f"{name}: steps have shape {tuple(steps.shape)}, expected [{length}] or [{batch_size}, {length}]"
            )
        if mask is None:
            valid = torch.ones(batch_size, length, dtype=torch.bool, device=steps.device)
        else:
            valid = torch.as_tensor(mask, device=steps.device).bool()
            if valid.shape != (batch_size, length):
                raise ValueError(f"{name}: mask has shape {tuple(valid.shape)}, expected [{batch_size}, {length}]")
        # Running maximum of earlier valid steps, starting from the tail's last step.
        masked = torch.where(valid, steps, torch.full_like(steps, _NO_STEP))
        running = torch.cummax(torch.cat([tail.last_step[:, None], masked], dim=1), dim=1).values
        before = running[:, :-1]
        if bool((valid & (steps < before)).any()):
            raise ValueError(
                f"{name}: steps must be non-decreasing along the stream and not go back before earlier steps"
            )
        new_step = valid & (steps > before)
        segment = tail.segments[:, None] + torch.cumsum(new_step.long(), dim=1) - 1
        position = tail.tokens[:, None] + torch.cumsum(valid.long(), dim=1) - 1
        return StreamLayout(steps, valid, segment.clamp(min=0), position.clamp(min=0))

    def tail(self, before: StreamTail | None = None) -> StreamTail:
        """What a continuation of this stream needs: the tail after these tokens."""
        b = self.steps.shape[0]
        before = before if before is not None else StreamTail.empty(b, self.steps.device)
        masked = torch.where(self.valid, self.steps, torch.full_like(self.steps, _NO_STEP))
        last = torch.maximum(before.last_step, masked.max(dim=1).values if masked.numel() else before.last_step)
        has = self.valid.any(dim=1)
        seg_end = torch.where(
            has,
            torch.where(self.valid, self.segment, torch.zeros_like(self.segment)).max(dim=1).values + 1,
            before.segments,
        )
        return StreamTail(last, seg_end, before.tokens + self.valid.long().sum(dim=1))

    def index_in_step(self) -> Tensor:
        """[B, T] long: each token's index among the valid tokens of its step (a patch's place in
        its frame), 0 at padding. A step never spans two session calls, so the layout suffices."""
        b, t = self.segment.shape
        local = self.segment - self.segment.min(dim=1, keepdim=True).values  # in [0, T)
        never = torch.full((b, t), torch.iinfo(torch.long).max, dtype=torch.long, device=local.device)
        first = never.scatter_reduce(1, local, torch.where(self.valid, self.position, never), "amin")
        return torch.where(self.valid, self.position - first.gather(1, local), torch.zeros_like(self.position))

    def cat(self, other: StreamLayout) -> StreamLayout:
        """This layout followed by ``other`` along the token axis."""
        return StreamLayout(*(torch.cat([a, b], dim=1) for a, b in zip(self.fields(), other.fields(), strict=True)))

    def select(self, columns: Tensor) -> StreamLayout:
        """Keep the token columns where ``columns`` ([T] bool) is True."""
        return StreamLayout(*(f[:, columns] for f in self.fields()))

    def fields(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return self.steps, self.valid, self.segment, self.position


def as_batch(x: Tensor, name: str) -> int:
    """Batch size of a stream's input: ids [B, T] or embeddings [B, T, D]."""
    if x.dim() not in (2, 3):
        raise ValueError(f"{name}: expected token ids [B, T] or embeddings [B, T, D], got shape {tuple(x.shape)}")
    return x.shape[0]
