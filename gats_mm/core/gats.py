"""The GATS layer: gather, attend, scatter (paper section 2.1), with steering (section 2.2).

For a query token at step s, the *gathered set* G holds, for every modality m, the last N_m
valid tokens of stream m whose step is <= s ("last" in stream order). Each gathered activation is
projected to the shared width d by p_m, a learned embedding of (modality, recency rank inside its
window) is added (rank 0 is the most recent), and one pre-LN transformer block of width d
(self-attention over G, GELU MLP) is evaluated at the query. Its output z scatters back into the
steered stream as x <- x + g_m(z) * r_m(z).

Readings of the paper that it does not spell out:

- The gate. "A linear transformation followed by a layer norm" of a scalar is degenerate; we use
  g_m(z) = sigmoid(w_m . LayerNorm(z) + b_m), a scalar in [0, 1] per token.
- r_m starts at zero, so a fresh GATS changes nothing. A modality declared ``identity=True``
  (the Flamingo case, section 2.4: p_m and r_m are identities, D_m == d) has no r_m to zero; its
  gate bias starts at -6 (g ~ 0.0025), nearly closed.
- The paper updates "each selected x_i in G" and leaves "unselected input elements unaltered".
  When more than N_m tokens of a stream share a step, a query can fall outside its own window
  (later tokens of its step are more recent): such a query is left unaltered.
- Dropping a modality for a sample (classifier-free guidance, section 3.1) removes its tokens
  from every gather of that sample; its own tokens are then outside their windows and unaltered.

Cost. A layer never builds a T x T matrix: windows are found by binary search over each stream's
steps and gathered, O(T * sum N_m * d); one step of queries over its own stream without padding
(a frame's codes, a decoded token) takes that stream's newest tokens by slicing, no search. Keys
and values of a gathered token depend on its recency rank through the layer norm, LN(p(x) +
e_j); we expand that layer norm exactly (mean, variance and the cross term p(x) . e_j) so the
key/value projection runs once per token, not once per (query, slot) pair. Queries of one step
share one gathered set (a whole image, a whole frame): its keys and values are built once and
the step's queries attend to them together, those of every steered stream fed at that step (a
frame and its action tokens) in one pass of the block (:meth:`GATSLayer._steer_step`). A source
no longer than its window (a caption) is not built per query at all: scores against its tokens
and against the recency slots are taken apart and combined per slot (:class:`Window`). In a
streaming session a stream that gets no new tokens keeps its built window (:meth:`Memory.whole`):
a caption's tokens reuse the image's. Only queries inside their own window finish the block.
:mod:`gats_mm.core.reference` computes the same layer the direct, quadratic way.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from gats_mm.core.streams import StreamLayout
from gats_mm.core.transformer import patch_positions

_BIG = torch.iinfo(torch.long).max
_IDENTITY_GATE_BIAS = -6.0


@dataclass(frozen=True)
class Modality:
    """One stream as GATS sees it.

    name: the stream's key. width: D_m, its component's width. context: N_m, how many of its
    latest tokens each query gathers. steered: whether GATS writes updates back into it (an
    unsteered modality only supplies keys and values). identity: p_m (and r_m, if steered) are
    identities; requires width == the GATS width. grid: set (a side G) when every step of the
    stream is a G x G frame of patches in raster order (an image, a camera frame); its recency
    embedding then starts at the patches' 2-D positions (:func:`recency_init`).
    """

    name: str
    width: int
    context: int
    steered: bool = True
    identity: bool = False
    grid: int | None = None

    def __post_init__(self):
        if self.width < 1 or self.context < 1:
            raise ValueError(f"modality {self.name!r}: width and context must be >= 1")
        if self.grid is not None and self.grid < 1:
            raise ValueError(f"modality {self.name!r}: grid must be None or a side >= 1, got {self.grid}")


RECENCY_GRID_RMS = 0.5


def recency_init(modality: Modality, width: int) -> Tensor:
    """The starting (modality, recency) embedding of ``modality``: [N_m, width].

    N(0, 0.02) in general. For a stream of G x G frames (``modality.grid``) the slots of a
    window that ends at a frame's last patch hold that frame in reverse raster order, so slot j
    starts at the fixed 2-D sine-cosine position (:func:`gats_mm.core.transformer.patch_positions`)
    of patch (G² - 1 - j) mod G², at RMS ``RECENCY_GRID_RMS`` per channel. The table is still
    learned. From a random table a query can tell where a gathered patch lies only from the
    component's own activations: one GATS layer reading the effector's position off a
    pretrained vision model's frame features stayed at the bins' entropy for 300 steps and
    reached a held-out loss of 1.06 after 1000; from the grid, 0.81 after 300 and 0.37 after 500
    (``benchmarks/recency_probe.py``, ``docs/decisions.md``).
    """
    if modality.grid is None:
        return torch.randn(modality.context, width) * 0.02
    if width % 4:
        raise ValueError(f"modality {modality.name!r}: grid positions need a GATS width divisible by 4, got {width}")
    patches = modality.grid**2
    rank = torch.arange(modality.context)
    return patch_positions(modality.grid, width, RECENCY_GRID_RMS)[(patches - 1 - rank) % patches]


@dataclass(frozen=True)
class Memory:
    """The tokens of one stream that a GATS layer may still gather, held as their keys and
    values factored by :meth:`GATSLayer._factors`: a streaming session computes a token's once,
    when it arrives, however many later steps gather it.

    kv: [B, S, 2d]; inv_std: [B, S, N] (token x recency slot); steps, valid: [B, S]; slot: [N, 2d],
    the recency slots' share of every key and value (one per layer and stream, not per token).
    ``built`` caches what :meth:`whole` builds from these (a memory is never changed, only replaced).
    """

    kv: Tensor
    inv_std: Tensor
    steps: Tensor
    valid: Tensor
    slot: Tensor
    built: dict = field(default_factory=dict, compare=False, repr=False)

    def cat(self, other: Memory) -> Memory:
        tokens = (torch.cat([a, b], dim=1) for a, b in zip(self.tokens(), other.tokens(), strict=True))
        return Memory(*tokens, self.slot)

    def tokens(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The per-token fields, each [B, S, ...]."""
        return self.kv, self.inv_std, self.steps, self.valid

    def last(self, n: int) -> Memory:
        """The last ``n`` valid tokens of each sample, compacted to [B, n] (left-padded); as it is
        when it holds no more than ``n`` tokens at all."""
        if self.valid.shape[1] <= n:
            return self
        if bool(self.valid[:, -n:].all()):  # the newest n columns are all valid: they are the last n
            return Memory(*(field[:, -n:] for field in self.tokens()), self.slot)
        b = self.valid.shape[0]
        from_end = torch.flip(torch.cumsum(torch.flip(self.valid.long(), [1]), dim=1), [1])  # 1 = newest
        rows, cols = (self.valid & (from_end <= n)).nonzero(as_tuple=True)
        slots = (n - from_end)[rows, cols]
        kept = []
        for column in self.tokens():
            out = column.new_zeros(b, n, *column.shape[2:])
            out[rows, slots] = column[rows, cols]
            kept.append(out)
        return Memory(*kept, self.slot)

    def newest(self) -> Tensor:
        """[B, 1]: each sample's latest step among its valid tokens (-1 when it has none)."""
        if "newest" not in self.built:
            self.built["newest"] = torch.where(self.valid, self.steps, -1).amax(1, keepdim=True)
        return self.built["newest"]

    def whole(self, n: int, heads: int) -> Window:
        """The window of a query whose step is at or after :meth:`newest`: the last ``n`` valid
        tokens, the same for every such query; sliced when every token is valid (:meth:`Window.newest`),
        else found and gathered. Built once per memory, so a streaming session builds a stream's
        window again only when the stream gets new tokens (a caption decoded against an image, an
        agent's steps against its instruction)."""
        if (n, heads) not in self.built:
            if bool(self.valid.all()):
                self.built[n, heads] = Window.newest(self, n, heads)
            else:
                self.built[n, heads] = Window.of(self, *gather_windows(self.steps, self.valid, self.newest(), n), heads)
        return self.built[n, heads]


def window_ends(steps: Tensor, valid: Tensor, query_steps: Tensor) -> tuple[Tensor, Tensor]:
    """For each query, how many valid source tokens have a step <= the query's.

    steps, valid: [B, S] (steps non-decreasing over valid tokens); query_steps: [B, T_q].
    Returns ends [B, T_q] and order [B, S], the source's valid tokens first, in stream order, so
    that ``order[:, r]`` is the valid token of rank r. Binary search: O(T_q log S).
    """
    s = valid.shape[1]
    order = torch.argsort((~valid).int(), dim=1, stable=True)
    sorted_steps = steps.gather(1, order)
    sorted_steps = torch.where(torch.arange(s, device=steps.device) < valid.sum(1, keepdim=True), sorted_steps, _BIG)
    return torch.searchsorted(sorted_steps.contiguous(), query_steps.contiguous(), right=True), order


def gather_windows(steps: Tensor, valid: Tensor, query_steps: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """The gather step for one source stream.

    steps, valid: [B, S] the source stream; query_steps: [B, T_q]. Returns idx [B, T_q, n]
    (long, into the source's S axis) and ok [B, T_q, n] (bool): slot j of query q holds the
    (j+1)-th most recent valid source token with step <= step(q), when ``ok``.
    """
    return window_slots(*window_ends(steps, valid, query_steps), n)


def window_slots(ends: Tensor, order: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """:func:`gather_windows` from the source's :func:`window_ends` (ends [B, T_q], order [B, S])."""
    rank = ends[..., None] - 1 - torch.arange(n, device=ends.device)  # [B, T_q, n]
    idx = order.gather(1, rank.clamp(min=0).flatten(1)).view(rank.shape)
    return idx, rank >= 0


class GATSLayer(nn.Module):
    """One gather-attend-scatter layer over a fixed set of modalities (section 2.1).

    Args:
        modalities: the streams, in a fixed order (it orders the gathered set).
        width: d, the shared width. heads: attention heads. mlp_width: the block's MLP width.
    """

    def __init__(self, modalities: Sequence[Modality], width: int, heads: int, mlp_width: int):
        super().__init__()
        if width % heads:
            raise ValueError(f"GATS width {width} is not divisible by {heads} heads")
        self.modalities = {m.name: m for m in modalities}
        if len(self.modalities) != len(modalities):
            raise ValueError("modality names must be unique")
        if not any(m.steered for m in modalities):
            raise ValueError("GATS needs at least one steered modality")
        self.width, self.heads = width, heads
        self.proj = nn.ModuleDict()
        self.recency = nn.ParameterDict()
        self.readout = nn.ModuleDict()
        self.gate_norm = nn.ModuleDict()
        self.gate = nn.ModuleDict()
        for m in modalities:
            if m.identity and m.width != width:
                raise ValueError(
                    f"modality {m.name!r}: identity projections need width {m.width} == GATS width {width}"
                )
            self.proj[m.name] = nn.Identity() if m.identity else nn.Linear(m.width, width)
            self.recency[m.name] = nn.Parameter(recency_init(m, width))
            if m.steered:
                if m.identity:
                    self.readout[m.name] = nn.Identity()
                else:
                    self.readout[m.name] = nn.Linear(width, m.width)
                    nn.init.zeros_(self.readout[m.name].weight)
                    nn.init.zeros_(self.readout[m.name].bias)
                self.gate_norm[m.name] = nn.LayerNorm(width)
                self.gate[m.name] = nn.Linear(width, 1)
                nn.init.zeros_(self.gate[m.name].weight)
                nn.init.constant_(self.gate[m.name].bias, _IDENTITY_GATE_BIAS if m.identity else 0.0)
        self.ln1 = nn.LayerNorm(width)
        self.query = nn.Linear(width, width)
        self.key_value = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)
        self.ln2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, mlp_width), nn.GELU(), nn.Linear(mlp_width, width))

    # -- public, one layer on its own ------------------------------------------------------------

    def forward(
        self,
        xs: Mapping[str, Tensor],
        steps: Mapping[str, Tensor] | None = None,
        mask: Mapping[str, Tensor] | None = None,
        drop: Mapping[str, Tensor] | None = None,
    ) -> dict[str, Tensor]:
        """xs: {name: [B, T_m, D_m]} activations; steps: {name: [T_m] or [B, T_m]} (default one
        per token); mask: {name: [B, T_m]} True for real tokens; drop: {name: [B]} True removes
        that modality from the sample's gathers. Returns xs with steered streams updated."""
        layouts = layouts_for(xs, steps, mask)
        return self.run(xs, layouts, drop)[0]

    def gathered(
        self,
        steps: Mapping[str, Tensor],
        mask: Mapping[str, Tensor] | None = None,
        drop: Mapping[str, Tensor] | None = None,
    ) -> dict[str, dict[str, Tensor]]:
        """The gathered set of every token: {query stream: {source stream: idx [B, T_q, N_m]}},
        indices into the source stream, most recent first, -1 for an empty slot."""
        layouts = {m: StreamLayout.build(*_steps_shape(s), s, (mask or {}).get(m), name=m) for m, s in steps.items()}
        valid = {m: _gatherable(lay.valid, (drop or {}).get(m)) for m, lay in layouts.items()}
        out = {}
        for q, lq in layouts.items():
            out[q] = {}
            for m in self.modalities:
                if m in layouts:
                    idx, ok = gather_windows(layouts[m].steps, valid[m], lq.steps, self.modalities[m].context)
                    out[q][m] = torch.where(ok, idx, -1)
        return out

    # -- the layer ------------------------------------------------------------------------------

    def run(
        self,
        xs: Mapping[str, Tensor],
        layouts: Mapping[str, StreamLayout],
        drop: Mapping[str, Tensor] | None = None,
        memory: Mapping[str, Memory] | None = None,
        unused: Collection[str] = (),
    ) -> tuple[dict[str, Tensor], dict[str, Memory] | None]:
        """Apply the layer to new tokens ``xs`` laid out by ``layouts``.

        Streams named in ``unused`` still supply keys and values but are not steered: their
        updated activations would feed nothing (the caller knows; the result is then theirs
        unaltered).

        For streaming, ``memory`` holds the still-gatherable tokens of earlier calls (``{}`` on
        the first call); the layer then also returns the memory for the next call, each stream's
        last N_m valid tokens. With ``memory=None`` (a parallel forward) it returns None there.
        """
        unknown = set(xs) - set(self.modalities)
        if unknown:
            raise ValueError(f"GATS has no modality {sorted(unknown)}; it knows {list(self.modalities)}")
        drop = drop or {}
        u, new = {}, {}
        for name, x in xs.items():
            mod = self.modalities[name]
            if x.dim() != 3 or x.shape[-1] != mod.width:
                raise ValueError(f"{name}: expected activations [B, T, {mod.width}], got {tuple(x.shape)}")
            lay = layouts[name]
            u[name] = self.proj[name](x)
            kept = (memory or {}).get(name)
            slot = kept.slot if kept is not None else self._slot(name)
            new[name] = Memory(*self._factors(name, u[name]), lay.steps, _gatherable(lay.valid, drop.get(name)), slot)
        sources = {}
        for name in self.modalities:
            parts = [p for p in ((memory or {}).get(name), new.get(name)) if p is not None]
            if parts:
                sources[name] = parts[0].cat(parts[1]) if len(parts) == 2 else parts[0]
        out, kept = dict(xs), set(sources) - set(new)
        steered = [n for n, x in xs.items() if self.modalities[n].steered and x.shape[1] > 0 and n not in unused]
        if len(steered) > 1 and self._one_step(steered, new, sources):
            out |= self._steer_step(steered, xs, u, sources, kept, new[steered[0]].steps[:, :1])
        else:
            for name in steered:
                out[name] = self._steer(name, xs[name], u[name], new[name], sources, kept)
        if memory is None:
            return out, None
        return out, {name: src.last(self.modalities[name].context) for name, src in sources.items()}

    def _factors(self, name: str, u: Tensor) -> tuple[Tensor, Tensor]:
        """Keys and values of every (token, recency slot) pair of one stream, factored.

        u: [B, S, d]. Returns kv [B, S, 2d] and inv_std [B, S, N] such that, with the stream's
        :meth:`_slot` [N, 2d], key_value(LN1(u_t + e_j)) = inv_std[t, j] * (kv[t] + slot[j]) + bias:
        the layer norm of a sum, expanded exactly. The constant ``bias`` (:meth:`value_bias`) is
        left out: a key bias shifts every score of a query alike, which softmax ignores, and a
        value bias comes out of the attention unchanged (its weights sum to 1), so it is added
        after it. Both depend on the token alone, so a session computes them once per token.
        """
        return self.factored(u, self.factor_terms(name))

    def factor_terms(self, name: str) -> tuple[Tensor, Tensor]:
        """What :meth:`_factors` needs of the parameters alone, for stream ``name``: the folded
        key/value weight (:meth:`_kv_weight`) with the centred recency embedding e_c scaled by
        2 / d below it, [2d + N, d], and e_c's mean square per slot [N]. A decoder computes them
        once (:mod:`gats_mm.core.decoding`)."""
        e = self.recency[name]
        ec = e - e.mean(-1, keepdim=True)
        return torch.cat([self._kv_weight(), ec * (2 / self.width)]), ec.pow(2).mean(-1)

    def factored(self, u: Tensor, terms: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        """:meth:`_factors` of projections u [B, S, d] from their stream's :meth:`factor_terms`:
        one matmul of the centred u gives the keys and values and the cross terms 2 u_c . e_c / d."""
        weight, ec_square = terms
        var, mean = torch.var_mean(u, -1, correction=0, keepdim=True)
        kv, cross = ((u - mean) @ weight.T).split([2 * self.width, len(ec_square)], dim=-1)
        return kv, torch.rsqrt((var + ec_square + cross).clamp(min=0) + self.ln1.eps)

    def _slot(self, name: str) -> Tensor:
        """[N, 2d]: the recency slots' share of the keys and values (see :meth:`_factors`)."""
        e = self.recency[name]
        return (e - e.mean(-1, keepdim=True)) @ self._kv_weight().T

    def _kv_weight(self) -> Tensor:
        """[2d, d]: W diag(gamma), the key/value projection with LN1's scale folded in."""
        return self.key_value.weight * self.ln1.weight

    def value_bias(self) -> Tensor:
        """[d]: the constant part of every value, W_v beta + b_v."""
        return (self.key_value.weight @ self.ln1.bias + self.key_value.bias)[self.width :]

    def _attend(self, q: Tensor, windows: list[Window]) -> Tensor:
        """Queries q [B, U, L, d] of each unit attend to every source's window (:class:`Window`).
        Returns [B, U, L, d].

        When every window is built per unit, the sources are concatenated for one fused attention
        call. Otherwise scores and weighted values are taken per source: a window shared by all
        units meets all units' queries in one [U * L, n] matmul, and a factored one is never
        built at all."""
        b, u = q.shape[:2]
        ok = torch.cat([w.ok.expand(b, u, -1) for w in windows], dim=2)  # [B, U, N]
        ok = ok | ~ok.any(-1, keepdim=True)  # a unit with no keys holds only padding: keep it finite
        if all(w.kv is not None and w.kv.shape[1] == u for w in windows):
            # views, not einops: a decoded token runs this once per layer, where its parsing shows
            kv = torch.cat([w.kv for w in windows], dim=2) if len(windows) > 1 else windows[0].kv  # [B, U, N, 2d]
            k, v = kv.flatten(0, 1).unflatten(-1, (2, self.heads, -1)).permute(2, 0, 3, 1, 4)  # [B U, H, N, c]
            out = attention(
                q.flatten(0, 1).unflatten(-1, (self.heads, -1)).transpose(1, 2),  # [B U, H, L, c]
                k,
                v,
                None if bool(ok.all()) else ok.flatten(0, 1)[:, None, None],  # unmasked runs faster
            )
            return out.transpose(1, 2).flatten(2).unflatten(0, (b, u))
        q = rearrange(q, "b u l (h c) -> b h u l c", h=self.heads) * (self.width // self.heads) ** -0.5
        scores = torch.cat([w.scores(q) for w in windows], dim=-1)
        weights = scores.masked_fill(~rearrange(ok, "b u n -> b 1 u 1 n"), float("-inf")).softmax(-1)
        parts = weights.split([w.ok.shape[-1] for w in windows], dim=-1)  # [B, H, U, L, n] each
        out = sum(w.values(part) for w, part in zip(windows, parts, strict=True))
        return rearrange(out, "b h u l c -> b u l (h c)")

    def _one_step(self, names: Sequence[str], new: Mapping[str, Memory], sources: Mapping[str, Memory]) -> bool:
        """Do the new tokens of steered streams ``names`` form one step of queries, the same step
        in every stream, each inside its own window (no padding, no dropped rows, no more tokens
        than the window)? Then they share one gathered set (:meth:`_steer_step`)."""
        if any(new[n].steps.shape[1] > self.modalities[n].context for n in names):
            return False
        if not all(bool(new[n].valid.all()) and bool(sources[n].valid.all()) for n in names):
            return False
        steps = torch.cat([new[n].steps for n in names], dim=1)
        return bool((steps == steps[:, :1]).all())

    def _steer_step(
        self,
        names: Sequence[str],
        xs: Mapping[str, Tensor],
        u: Mapping[str, Tensor],
        sources: Mapping[str, Memory],
        kept: Collection[str],
        step: Tensor,
    ) -> dict[str, Tensor]:
        """Update steered streams whose new tokens are one step of queries, ``step`` [B, 1]
        (:meth:`_one_step`: a frame and its step's action tokens), in one pass of the block: their
        queries gather the same set, so its windows are built once and the queries of every
        stream attend to them together, through the block's shared attention and MLP; only the
        gates and read-outs are each stream's. Returns {name: updated x [B, T_m, D_m]}, the same
        as :meth:`_steer` per stream to float rounding."""
        b = step.shape[0]
        windows = self._windows(sources, kept, set(names), step)
        h = torch.cat([u[n] + F.embedding(_recency(b, u[n].shape[1], step.device), self.recency[n]) for n in names], 1)
        q = self.query(self.ln1(h))
        attended = self._attend(q[:, None], windows)[:, 0] + self.value_bias()
        parts = self.finish(h, attended).split([u[n].shape[1] for n in names], dim=1)
        return {n: xs[n] + self.gated_update(n, part) for n, part in zip(names, parts, strict=True)}

    def _windows(
        self, sources: Mapping[str, Memory], kept: Collection[str], whole: Collection[str], unit_steps: Tensor
    ) -> list[Window]:
        """Every source's window for units of queries at ``unit_steps`` [B, U], leaving out those
        no unit can see. A source in ``whole`` (the queries' own stream, when one step of its
        queries is one unit) is seen all, as is one this call left alone (``kept``) whose every
        token is at or before every unit (:meth:`Memory.whole`); the others are searched."""
        windows = []
        for m, src in sources.items():
            n = self.modalities[m].context
            if m in whole or (m in kept and bool((unit_steps >= src.newest()).all())):
                window = src.whole(n, self.heads)
                if bool(window.ok.any()):
                    windows.append(window)
                continue
            idx, ok = gather_windows(src.steps, src.valid, unit_steps, n)  # [B, U, n]
            if not bool(ok.any()):
                continue  # no query of this call can see the source (e.g. text before the image)
            if idx.shape[1] > 1 and bool((idx == idx[:, :1]).all() and (ok == ok[:, :1]).all()):
                idx, ok = idx[:, :1], ok[:, :1]  # every unit gathers the same window: build it once
            windows.append(Window.of(src, idx, ok, self.heads))
        return windows

    def finish(self, h: Tensor, attended: Tensor) -> Tensor:
        """The rest of the block at queries h [..., d] given their attention read-out ``attended``
        (value bias included): z = a + MLP(LN2(a)) with a = h + out(attended)."""
        a = h + self.out(attended)
        return a + self.mlp(self.ln2(a))

    def gated_update(self, name: str, z: Tensor) -> Tensor:
        """Stream ``name``'s gated update g_m(z) * r_m(z) of the block's outputs z [..., d]."""
        return torch.sigmoid(self.gate[name](self.gate_norm[name](z))) * self.readout[name](z)

    def _steer(
        self,
        name: str,
        x: Tensor,
        u: Tensor,
        query: Memory,
        sources: Mapping[str, Memory],
        kept: Collection[str],
    ) -> Tensor:
        """Update the new tokens x [B, T, D] of steered stream ``name`` (the tail of its source),
        whose projections are u [B, T, d] and whose factored keys are ``query``. ``kept``: the
        sources that this call adds no tokens to (a session's earlier streams, see :meth:`Memory.whole`).

        Queries of one step share one gathered set, so keys and values are built once per
        *unit* (a run of same-step queries, cut into pieces of at most ``L`` queries) and each
        unit's queries attend to them together: [B * U, H, L, c] against [B * U, H, N, c]. A
        source whose window is the same for every unit is built once for all of them, and one
        that no unit can see is left out.
        """
        b, t = x.shape[:2]
        unit, place, unit_steps, length = query_units(query.steps)
        units, n_self = unit_steps.shape[1], self.modalities[name].context
        # one step of queries (one unit) sees all of its own stream so far
        windows = self._windows(sources, kept, {name} if units == 1 else (), unit_steps)
        if not windows:
            return x  # nothing gatherable: every query is padding

        # Is each query inside its own window, and at which recency rank? One step of queries over
        # a stream with no padding or dropped rows (a caption token, a frame): the number of newer
        # tokens of its step, no search needed.
        if units == 1 and bool(sources[name].valid.all()):
            recency = _recency(b, t, x.device)
        else:
            own = window_ends(sources[name].steps, sources[name].valid, query.steps)[0]  # of each query in its stream
            rank = torch.cumsum(sources[name].valid.long(), dim=1)[:, -t:] - 1  # of each new token among valid ones
            recency = own - 1 - rank
        selected = query.valid & (recency < n_self)

        h = u + F.embedding(recency.clamp(0, n_self - 1), self.recency[name])  # its backward: ~6x an index's
        q = self.query(self.ln1(h))
        # Do the units tile the stream in order (one step of queries, or one query per step)? One unit
        # of all queries always does.
        tiled = (units == 1 and length == t) or (
            units * length == t and bool((unit * length + place == torch.arange(t, device=x.device)).all())
        )
        if tiled:  # a view
            attended = self._attend(q.view(b, units, length, -1), windows).flatten(1, 2)
        else:
            rows = torch.arange(b, device=x.device)[:, None].expand_as(unit)
            q = q.new_zeros(b, units, length, q.shape[-1]).index_put((rows, unit, place), q)
            attended = self._attend(q, windows)[rows, unit, place]
        attended = attended + self.value_bias()
        # Only selected queries are updated: finish the block and scatter for those alone.
        every = bool(selected.all())
        picked = (slice(None),) if every else selected.nonzero(as_tuple=True)
        update = self.gated_update(name, self.finish(h[picked], attended[picked]))  # [M, D], or [B, T, D]
        return x + update if every else x.index_put(picked, x[picked] + update)


@dataclass(frozen=True)
class Window:
    """One source's window slots for every unit of queries, as attention reads them.

    A slot's key and value are scale * (kv[token] + slot[j]) (:meth:`GATSLayer._factors`), with
    scale = inv_std[token, j]. Built (``kv`` [B, U or 1, n, 2d], U = 1 when every unit gathers
    the same window) they cost n x 2d per unit. A source of no more tokens than a window (a
    caption under its 64-token context) is kept *factored* instead, never built: a query's score
    of slot j is scale * (q . k[token] + q . k_slot[j]), from q against the source's S tokens and
    the n slots, and its weighted value sum_j w_j scale (v[token] + v_slot[j]) likewise; that is
    O(L (S + n)) per unit and head, against n x 2d: for the bimodal model's caption, 8 heads x
    (40 + 64) against 64 x 256.

    ok: [B, U or 1, n], which slots hold a token.
    """

    ok: Tensor
    heads: int
    kv: Tensor | None = None  # built: [B, U or 1, n, 2d]
    src: Memory | None = None  # factored: the source, its slots' tokens idx and scales [B, U, n]
    idx: Tensor | None = None
    scale: Tensor | None = None

    @classmethod
    def of(cls, src: Memory, idx: Tensor, ok: Tensor, heads: int) -> Window:
        """The window slots idx [B, U, n] (with ``ok``) of source ``src``: factored when the
        source has no more tokens than a window and the units do not share one, else built."""
        b, n = idx.shape[0], idx.shape[-1]
        token = idx + src.steps.shape[1] * torch.arange(b, device=idx.device)[:, None, None]  # into B * S
        slot = token * n + torch.arange(n, device=idx.device)  # into B * S * n
        scale = src.inv_std.flatten().index_select(0, slot.flatten()).view(*idx.shape)
        if idx.shape[1] > 1 and src.steps.shape[1] <= n:
            return cls(ok, heads, src=src, idx=idx, scale=scale)
        kv = src.kv.flatten(0, 1).index_select(0, token.flatten()).view(*idx.shape, -1)
        return cls(ok, heads, kv=scale[..., None] * (kv + src.slot))

    @classmethod
    def newest(cls, src: Memory, n: int, heads: int) -> Window:
        """The window of a query at or after every token of ``src``, a source with no invalid
        token: its last min(S, n) tokens, slot j holding token S - 1 - j; built [B, 1, min(S, n), 2d]
        by slicing, no search or gather (the slots a longer window would add hold no token)."""
        kv = newest_slots(src.kv, src.inv_std, src.slot, min(src.steps.shape[1], n))
        return cls(kv.new_ones(kv.shape[0], 1, kv.shape[1], dtype=torch.bool), heads, kv=kv[:, None])

    def scores(self, q: Tensor) -> Tensor:
        """q [B, H, U, L, c] (scaled) -> scores [B, H, U, L, n]."""
        if self.kv is not None:
            k = rearrange(self.kv, "b u n (two h c) -> two b h u n c", two=2, h=self.heads)[0]
            if k.shape[2] == 1:  # shared: the units' queries are one [U * L] matrix, never copied
                return (q.flatten(2, 3) @ k[:, :, 0].transpose(-1, -2)).unflatten(2, q.shape[2:4])
            return q @ k.transpose(-1, -2)
        k, k_slot = self._split(0)
        dense = (q.flatten(2, 3) @ k.transpose(-1, -2)).unflatten(2, q.shape[2:4])  # [B, H, U, L, S]
        # einsum, not a broadcast matmul: that one's backward would sum a [B, U]-fold copy of k_slot's gradient
        return self._scale() * (dense.gather(-1, self._at(q.shape)) + torch.einsum("bhulc,hnc->bhuln", q, k_slot))

    def values(self, w: Tensor) -> Tensor:
        """Attention weights w [B, H, U, L, n] -> weighted values [B, H, U, L, c]."""
        if self.kv is not None:
            v = rearrange(self.kv, "b u n (two h c) -> two b h u n c", two=2, h=self.heads)[1]
            return (w.flatten(2, 3) @ v[:, :, 0]).unflatten(2, w.shape[2:4]) if v.shape[2] == 1 else w @ v
        v, v_slot = self._split(1)
        w = w * self._scale()
        s = self.src.kv.shape[1]
        dense = w.new_zeros(*w.shape[:-1], s).scatter_add(-1, self._at(w.shape), w)  # a window holds a token once
        return (dense.flatten(2, 3) @ v).unflatten(2, w.shape[2:4]) + torch.einsum("bhuln,hnc->bhulc", w, v_slot)

    def _split(self, which: int) -> tuple[Tensor, Tensor]:
        """Keys (0) or values (1) of the source's tokens [B, H, S, c] and of the slots [H, n, c]."""
        tokens = rearrange(self.src.kv, "b s (two h c) -> two b h s c", two=2, h=self.heads)[which]
        slots = rearrange(self.src.slot, "n (two h c) -> two h n c", two=2, h=self.heads)[which]
        return tokens, slots

    def _scale(self) -> Tensor:
        return rearrange(self.scale, "b u n -> b 1 u 1 n")

    def _at(self, shape: torch.Size) -> Tensor:
        """The slots' tokens as an index into the last axis of [B, H, U, L, S]."""
        return rearrange(self.idx, "b u n -> b 1 u 1 n").expand(*shape[:-1], self.idx.shape[-1])


def newest_slots(kv: Tensor, inv_std: Tensor, slot: Tensor, m: int) -> Tensor:
    """The first m window slots [B, m, 2d] of a query at or after every token of a source with
    no invalid token, from its factored keys and values (:class:`Memory`: kv [B, S, 2d], inv_std
    [B, S, N], slot [N, 2d]; m <= S): slot j holds token S - 1 - j, scaled by inv_std[S - 1 - j, j]."""
    tokens = kv[:, -m:].flip(1)  # [B, m, 2d], the newest first
    scale = inv_std[:, -m:].flip(1).diagonal(dim1=1, dim2=2)  # [B, m]
    return scale[..., None] * (tokens + slot[:m])


def query_units(steps: Tensor) -> tuple[Tensor, Tensor, Tensor, int]:
    """Group queries [B, T] by step into units of at most ``L`` queries that share a gathered set.

    A run of equal steps is one gathered set; runs are cut into pieces of L = ceil(T / R)
    queries (R: the most runs a sample has), so units hold at most 2 R and padded slots at most
    about 4 T whatever the mix of long and short runs. Returns unit [B, T], place [B, T] (a
    query's index inside its unit), unit_steps [B, U] and L.
    """
    b, t = steps.shape
    arange = torch.arange(t, device=steps.device).expand(b, t)
    if t == 1 or bool((steps == steps[:, :1]).all()):  # one step of queries (a frame, a token): one unit
        return torch.zeros_like(steps), arange, steps[:, :1], t
    change = torch.ones_like(steps, dtype=torch.bool)
    change[:, 1:] = steps[:, 1:] != steps[:, :-1]
    run = torch.cumsum(change.long(), dim=1) - 1
    runs = int(run.max()) + 1
    length = -(-t // runs)
    offset = arange - torch.cummax(torch.where(change, arange, 0), dim=1).values  # place inside the run
    run_length = torch.zeros(b, runs, dtype=torch.long, device=steps.device).scatter_add_(1, run, torch.ones_like(run))
    units_per_run = -(-run_length // length)
    first_unit = torch.cumsum(units_per_run, dim=1) - units_per_run
    unit = first_unit.gather(1, run) + offset // length
    unit_steps = steps.new_zeros(b, int(unit.max()) + 1).scatter_(1, unit, steps)
    return unit, offset % length, unit_steps, length


class GATS(nn.Module):
    """A stack of ``depth`` GATS layers sharing hyperparameters (section 2.3).

    Args:
        modalities: the streams (see :class:`Modality`).
        depth: K, number of layers. width: d. heads: attention heads. mlp_width: default 4 * d.
    """

    def __init__(
        self, modalities: Sequence[Modality], depth: int, width: int, heads: int, mlp_width: int | None = None
    ):
        super().__init__()
        if depth < 1:
            raise ValueError(f"GATS depth must be >= 1, got {depth}")
        self.modalities = {m.name: m for m in modalities}
        self.config = dict(depth=depth, width=width, heads=heads, mlp_width=mlp_width or 4 * width)
        self.layers = nn.ModuleList(GATSLayer(modalities, width, heads, self.config["mlp_width"]) for _ in range(depth))

    @property
    def depth(self) -> int:
        return len(self.layers)


def layouts_for(
    xs: Mapping[str, Tensor], steps: Mapping[str, Tensor] | None, mask: Mapping[str, Tensor] | None
) -> dict[str, StreamLayout]:
    """Lay out each stream of ``xs`` (ids [B, T] or activations [B, T, D]) from optional steps and masks."""
    steps, mask = steps or {}, mask or {}
    return {
        m: StreamLayout.build(x.shape[0], x.shape[1], steps.get(m), mask.get(m), device=x.device, name=m)
        for m, x in xs.items()
    }


CPU_MIN_HEAD_WIDTH = 16
CPU_PAD_MIN_QUERIES = 64


def attention(q: Tensor, k: Tensor, v: Tensor, allowed: Tensor | None) -> Tensor:
    """Scaled dot-product attention of q [B, H, L, c] over k, v [B, H, N, c] where ``allowed``
    [B, 1, 1, N] (or broadcastable; None: everywhere) is True. Returns [B, H, L, c].

    On CPU, heads narrower than ``CPU_MIN_HEAD_WIDTH`` channels (the bimodal GATS's 16 heads of 8)
    are zero-padded to it when they hold at least ``CPU_PAD_MIN_QUERIES`` queries: the zeros add
    nothing to q . k or to the weighted values, and PyTorch's CPU attention kernel runs a
    16-channel head about twice as fast as an 8-channel one (``benchmarks/attention_width.py``);
    with fewer queries the padding's copies cost more than they save (one caption token's query
    against a 320-key window: 155 µs padded, 35 plain). Elsewhere the call is PyTorch's as it is.
    """
    c = q.shape[-1]
    if q.device.type != "cpu" or c >= CPU_MIN_HEAD_WIDTH or q.shape[-2] < CPU_PAD_MIN_QUERIES:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=allowed)
    q, k, v = (F.pad(t, (0, CPU_MIN_HEAD_WIDTH - c)) for t in (q, k, v))
    return F.scaled_dot_product_attention(q, k, v, attn_mask=allowed, scale=c**-0.5)[..., :c]


def _recency(b: int, t: int, device: torch.device) -> Tensor:
    """[B, T]: the recency ranks in their own window of T queries that are a stream's T newest
    tokens, one step, no padding: the number of newer tokens, T - 1 down to 0."""
    return torch.arange(t - 1, -1, -1, device=device).expand(b, t)


def _gatherable(valid: Tensor, drop: Tensor | None) -> Tensor:
    """Tokens a gather may select: valid ones, minus samples whose modality is dropped."""
    if drop is None:
        return valid
    drop = torch.as_tensor(drop, device=valid.device).bool()
    if drop.shape != valid.shape[:1]:
        raise ValueError(f"drop must be a [B] = [{valid.shape[0]}] bool tensor, got shape {tuple(drop.shape)}")
    return valid & ~drop[:, None]


def _steps_shape(steps: Tensor) -> tuple[int, int]:
    steps = torch.as_tensor(steps)
    return (1, steps.shape[0]) if steps.dim() == 1 else (steps.shape[0], steps.shape[1])
