"""The one transformer every component model uses (paper, Supplementary Materials).

Pre-layer-norm blocks (Xiong et al., 2020) with GELU MLPs, rotary positions over each stream's
valid tokens, and block-causal attention over steps: a token at step s sees
the stream's tokens with step <= s, and, when the model has a ``context`` of C steps, only those
of the stream's last C distinct steps up to its own (the paper's vision model sees the last 4
frames). Rotary positions are relative, so a bounded context can run for ever.

The model is used layer by layer by :class:`gats_mm.Composite`: :meth:`Transformer.embed`, then
each of ``blocks`` with an :class:`AttentionContext`, then ``norm``. Each block returns its keys
and values, which streaming sessions keep as a KV cache.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gats_mm.core.checkpoint import Pretrained
from gats_mm.core.streams import StreamLayout, as_batch

KV = tuple[Tensor, Tensor]


@dataclass(frozen=True)
class AttentionContext:
    """Everything a block needs to attend: rotary phases of the queries and which keys they see.

    cos, sin: [B, 1, T_q, head_width], laid out as :func:`apply_rotary` reads them; allowed:
    [B, 1, T_q, T_k] bool, or None when every query sees every key (attention then runs
    unmasked, which is faster).
    """

    cos: Tensor
    sin: Tensor
    allowed: Tensor | None


def rotary(positions: Tensor, head_width: int, base: float = 10000.0) -> tuple[Tensor, Tensor]:
    """Rotary phases for integer positions [B, T]: cos [B, 1, T, head_width], the half-width
    phases' cosines twice, and sin, their sines negated then as they are (see :func:`apply_rotary`)."""
    half = head_width // 2
    inv_freq = base ** (-torch.arange(half, device=positions.device, dtype=torch.float32) / half)
    angles = positions.float()[:, None, :, None] * inv_freq
    cos, sin = angles.cos(), angles.sin()
    return torch.cat([cos, cos], dim=-1), torch.cat([-sin, sin], dim=-1)


def apply_rotary(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate the two halves (x1, x2) of x: [..., B, H, T, head_width] by the phases of :func:`rotary`:
    (x1 cos - x2 sin, x2 cos + x1 sin), as x * cos + (x2, x1) * (-sin, sin) in four operations
    (a block runs it once, on its queries and keys stacked: [2, B, H, T, head_width])."""
    if x.dtype != torch.float32:
        return apply_rotary(x.float(), cos, sin).type_as(x)
    return x * cos + x.roll(x.shape[-1] // 2, dims=-1) * sin


def block_causal(queries: StreamLayout, keys: StreamLayout, context: int | None) -> Tensor:
    """Which keys each query sees: [B, 1, T_q, T_k] bool.

    A query at step s sees valid keys with step <= s, and with a context of C steps only keys in
    the C most recent of the stream's distinct steps up to its own. Padded queries see every
    valid key (their outputs are discarded; this only keeps softmax finite).
    """
    allowed = keys.valid[:, None, :] & (keys.steps[:, None, :] <= queries.steps[:, :, None])
    if context is not None:
        allowed = allowed & (keys.segment[:, None, :] > queries.segment[:, :, None] - context)
    allowed = allowed | (~queries.valid[:, :, None] & keys.valid[:, None, :])
    return allowed[:, None]


class SelfAttention(nn.Module):
    """Multi-head self-attention with rotary positions through ``F.scaled_dot_product_attention``."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        if width % heads or (width // heads) % 2:
            raise ValueError(f"width {width} must split into {heads} heads of even width")
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)

    def forward(self, x: Tensor, ctx: AttentionContext, past: KV | None = None) -> tuple[Tensor, KV]:
        """x: [B, T, D] -> ([B, T, D], (keys, values) [B, H, T_past + T, D / H])."""
        qkv = self.qkv(x).unflatten(-1, (3, self.heads, -1)).permute(2, 0, 3, 1, 4)  # [3, B, H, T, c]
        (q, k), v = apply_rotary(qkv[:2], ctx.cos, ctx.sin), qkv[2]  # queries and keys rotated at once
        if past is not None:
            k, v = torch.cat([past[0], k], dim=2), torch.cat([past[1], v], dim=2)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=ctx.allowed)
        return self.out(y.transpose(1, 2).flatten(2)), (k, v)


class Block(nn.Module):
    """Pre-LN transformer block: x + Attention(LN(x)), then x + MLP(LN(x)) with GELU."""

    def __init__(self, width: int, heads: int, mlp_width: int):
        super().__init__()
        self.ln1 = nn.LayerNorm(width)
        self.attn = SelfAttention(width, heads)
        self.ln2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, mlp_width), nn.GELU(), nn.Linear(mlp_width, width))

    def forward(self, x: Tensor, ctx: AttentionContext, past: KV | None = None) -> tuple[Tensor, KV]:
        """x: [B, T, D] -> ([B, T, D], this block's keys and values including ``past``)."""
        a, kv = self.attn(self.ln1(x), ctx, past)
        x = x + a
        return x + self.mlp(self.ln2(x)), kv


class Transformer(Pretrained, nn.Module):
    """A component model: token ids [B, T] (``vocab_size`` set) or embeddings [B, T, width] in.

    Args:
        vocab_size: size of the token embedding table; None when the model takes embeddings.
        width, depth, heads: D, number of blocks L, attention heads.
        mlp_width: hidden width of each MLP (default 4 * width).
        context: attention reach in steps of this stream (None: unbounded).
        patch_grid: if set (a side G), every step of the stream is a G x G frame of patches in
            raster order, and a fixed 2-D sine-cosine embedding of each token's (row, column)
            is added to its input: a ViT's absolute patch positions (MAE's fixed form).
            Rotary attention alone cannot place a token in a frame whose inputs are all alike
            (a fully masked MaskGIT image), and a row-major 1-D index hides the column.
    """

    kind = "transformer"

    def __init__(
        self,
        vocab_size: int | None,
        width: int,
        depth: int,
        heads: int,
        mlp_width: int | None = None,
        context: int | None = None,
        patch_grid: int | None = None,
    ):
        super().__init__()
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        if context is not None and context < 1:
            raise ValueError(f"context must be None or >= 1 steps, got {context}")
        self.config = dict(
            vocab_size=vocab_size,
            width=width,
            depth=depth,
            heads=heads,
            mlp_width=mlp_width or 4 * width,
            context=context,
            patch_grid=patch_grid,
        )
        self.width, self.depth, self.heads, self.context = width, depth, heads, context
        self.tokens = nn.Embedding(vocab_size, width) if vocab_size is not None else None
        if patch_grid is not None:
            if patch_grid < 1 or width % 4:
                raise ValueError(f"patch_grid needs a side >= 1 and a width divisible by 4, got {patch_grid}, {width}")
            self.register_buffer("patches", patch_positions(patch_grid, width), persistent=False)
        else:
            self.patches = None
        self.blocks = nn.ModuleList(Block(width, heads, self.config["mlp_width"]) for _ in range(depth))
        self.norm = nn.LayerNorm(width)
        self.apply(_init)

    def checkpoint_config(self, directory: Path) -> dict:
        return dict(self.config)

    @classmethod
    def from_config(cls, config: dict, directory: Path) -> Transformer:
        return cls(**config)

    def embed(self, inputs: Tensor, layout: StreamLayout | None = None) -> Tensor:
        """Token ids [B, T] or embeddings [B, T, D] -> embeddings [B, T, D], plus the patch
        position embeddings when the model has them (which need the stream's ``layout``)."""
        x = self._embed_tokens(inputs)
        if self.patches is None:
            return x
        if layout is None:
            raise ValueError("a model with patch positions needs the stream layout to embed its tokens")
        index = layout.index_in_step()
        if index.numel() and int(index.max()) >= len(self.patches):
            raise ValueError(f"a step holds at most {len(self.patches)} tokens here, got {int(index.max()) + 1}")
        return x + self.patches[index]

    def _embed_tokens(self, inputs: Tensor) -> Tensor:
        if self.tokens is not None:
            if inputs.dim() != 2 or inputs.is_floating_point():
                raise ValueError(f"this model takes token ids [B, T], got {inputs.dtype} {tuple(inputs.shape)}")
            if inputs.numel() and (int(inputs.min()) < 0 or int(inputs.max()) >= self.tokens.num_embeddings):
                low, high = int(inputs.min()), int(inputs.max())
                raise ValueError(f"token ids must lie in [0, {self.tokens.num_embeddings}), got {low}..{high}")
            return self.tokens(inputs)
        if inputs.dim() != 3 or inputs.shape[-1] != self.width:
            raise ValueError(f"this model takes embeddings [B, T, {self.width}], got {tuple(inputs.shape)}")
        return inputs

    def attention_context(self, queries: StreamLayout, keys: StreamLayout) -> AttentionContext:
        """Rotary phases of ``queries`` and the block-causal mask from them to ``keys``."""
        cos, sin = rotary(queries.position, self.width // self.heads)
        allowed = block_causal(queries, keys, self.context)
        return AttentionContext(cos, sin, None if bool(allowed.all()) else allowed)

    def forward(self, inputs: Tensor, steps: Tensor | None = None, mask: Tensor | None = None) -> Tensor:
        """The model alone: inputs [B, T] or [B, T, D], steps [T] or [B, T] (default: one per
        token), mask [B, T] (True for real tokens) -> final hidden states [B, T, D] (0 at padding)."""
        return run_alone(self, inputs, steps, mask)


def run_alone(component: nn.Module, inputs: Tensor, steps: Tensor | None, mask: Tensor | None) -> Tensor:
    """Any component (``embed``, ``attention_context``, ``blocks``, ``norm``) run by itself, no
    GATS: inputs [B, T] or [B, T, D] -> final hidden states [B, T, D], 0 at padding."""
    layout = StreamLayout.build(as_batch(inputs, "inputs"), inputs.shape[1], steps, mask, device=inputs.device)
    x = component.embed(inputs, layout)
    ctx = component.attention_context(layout, layout)
    for block in component.blocks:
        x, _ = block(x, ctx)
    return component.norm(x).masked_fill(~layout.valid[..., None], 0.0)


def patch_positions(grid: int, width: int, scale: float = 0.02) -> Tensor:
    """Fixed 2-D sine-cosine positions of a grid x grid frame in raster order: [grid**2, width].

    Half the channels encode the row, half the column, each as sin and cos at geometric
    frequencies (the 1-D transformer positions of Vaswani et al. per axis, as MAE does). Scaled
    to ``scale`` per channel (RMS), the size of a freshly initialised token embedding, so that
    neither drowns the other at the start of training."""
    quarter = width // 4
    freq = 1.0 / 10000 ** (torch.arange(quarter, dtype=torch.float32) / quarter)
    row, col = torch.meshgrid(torch.arange(grid), torch.arange(grid), indexing="ij")
    angles = [axis.flatten().float()[:, None] * freq for axis in (row, col)]
    table = torch.cat([f(a) for a in angles for f in (torch.sin, torch.cos)], dim=1)
    return table * (scale * 2**0.5)


def _init(module: nn.Module) -> None:
    """GPT-2 style initialisation: normal(0, 0.02) weights, zero biases."""
    if isinstance(module, nn.Linear | nn.Embedding):
        nn.init.normal_(module.weight, std=0.02)
        if getattr(module, "bias", None) is not None:
            nn.init.zeros_(module.bias)
