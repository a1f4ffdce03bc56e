"""The GATS layer computed the direct, quadratic way, as the test and benchmark reference.

Every (query, token) pair is tested for membership in the query's gathered set G with a dense
[T_q, T] mask, and each gathered token is embedded with its recency rank, layer-normed and
projected per pair, exactly as section 2.1 reads. O(T^2 d): use it on small inputs only.
:meth:`gats_mm.core.gats.GATSLayer.run` must agree with it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import Tensor

from gats_mm.core.gats import GATSLayer, _gatherable, layouts_for


def dense_gats_layer(
    layer: GATSLayer,
    xs: Mapping[str, Tensor],
    steps: Mapping[str, Tensor] | None = None,
    mask: Mapping[str, Tensor] | None = None,
    drop: Mapping[str, Tensor] | None = None,
) -> dict[str, Tensor]:
    """Same inputs and outputs as ``layer(xs, steps, mask, drop)``."""
    layouts = layouts_for(xs, steps, mask)
    names = [m for m in layer.modalities if m in xs]
    valid = {m: _gatherable(layouts[m].valid, (drop or {}).get(m)) for m in names}
    out = dict(xs)
    for q in names:
        if not layer.modalities[q].steered:
            continue
        sq = layouts[q].steps  # [B, T_q]
        ys, members, ranks = [], [], {}
        for m in names:
            sm, vm = layouts[m].steps, valid[m]
            seen = vm[:, None, :] & (sm[:, None, :] <= sq[:, :, None])  # [B, T_q, T_m]
            valid_rank = torch.cumsum(vm.long(), 1) - 1
            rank = seen.sum(-1, keepdim=True) - 1 - valid_rank[:, None, :]  # recency, 0 = newest
            member = seen & (rank < layer.modalities[m].context)
            e = layer.recency[m][rank.clamp(0, layer.modalities[m].context - 1)]  # [B, T_q, T_m, d]
            ys.append(layer.proj[m](xs[m])[:, None] + e)
            members.append(member)
            ranks[m] = (rank, member)
        y = layer.ln1(torch.cat(ys, dim=2))  # [B, T_q, T, d]
        member = torch.cat(members, dim=2)
        rank, own = ranks[q]
        diag = torch.arange(sq.shape[1])
        selected = own[:, diag, diag] & layouts[q].valid
        h = layer.proj[q](xs[q]) + layer.recency[q][rank[:, diag, diag].clamp(0, layer.modalities[q].context - 1)]
        heads, d = layer.heads, layer.width
        qh = layer.query(layer.ln1(h)).unflatten(-1, (heads, d // heads))  # [B, T_q, H, c]
        k, v = layer.key_value(y).unflatten(-1, (2, heads, d // heads)).unbind(-3)  # [B, T_q, T, H, c]
        scores = torch.einsum("bqhc,bqkhc->bqhk", qh, k) / math.sqrt(d // heads)
        scores = scores.masked_fill(~member[:, :, None, :], float("-inf"))
        scores = torch.where(member.any(-1)[:, :, None, None], scores, 0.0)
        attended = torch.einsum("bqhk,bqkhc->bqhc", scores.softmax(-1), v).flatten(-2)
        a = h + layer.out(attended)
        z = a + layer.mlp(layer.ln2(a))
        update = torch.sigmoid(layer.gate[q](layer.gate_norm[q](z))) * layer.readout[q](z)
        out[q] = torch.where(selected[..., None], xs[q] + update, xs[q])
    return out
