"""Decoding one stream a token at a time against a streaming session (section 5.1's captions).

A caption is decoded one token per step while the image, fed before it, stays as it is.
:meth:`Session.step` serves every case (any streams, chunks, padding, dropped rows, evictions);
for one token its general bookkeeping (laying the step out, building its attention context,
finding and merging GATS windows and memories) costs more than the arithmetic. A
:class:`Decoder` takes one stream of a committed session over for up to ``capacity`` tokens and
prepares, once, what stays the same from token to token:

- the stream's rotary phases and attention masks at all its coming positions;
- per GATS layer, the windows of the other streams (built as :meth:`Memory.whole` builds them)
  at the head of one buffer whose tail is the stream's own window, rewritten at each token
  (:func:`gats_mm.core.gats.newest_slots`), so that one attention call reads both without a copy;
- each layer's parameter-only terms (:meth:`GATSLayer.factor_terms`, the value bias).

A token then runs the component's blocks and the GATS layers as a session step does, and its
outputs equal the session's to float rounding (``tests/test_decoding.py``). :meth:`Decoder.close`
hands the decoded tokens back to the session, which goes on as if it had stepped them itself.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gats_mm.core.compose import Session
from gats_mm.core.gats import GATSLayer, Memory, attention, newest_slots
from gats_mm.core.streams import StreamLayout
from gats_mm.core.transformer import AttentionContext, rotary


class _Layer:
    """One GATS layer as the decoded stream meets it: the other streams' windows, fixed, and
    its own window's tokens, growing."""

    def __init__(self, layer: GATSLayer, memory: dict[str, Memory], stream: str, capacity: int):
        own = memory[stream]
        if not bool(own.valid.all()):
            raise ValueError(f"{stream}: the decoder needs a GATS memory without padding (an unpadded prompt)")
        self.layer, self.stream, self.modality = layer, stream, layer.modalities[stream]
        self.terms, self.value_bias = layer.factor_terms(stream), layer.value_bias()
        self.first_recency, self.slot, self.steps = layer.recency[stream][0], own.slot, own.steps
        windows = [
            w
            for m, src in memory.items()
            if m != stream
            for w in [src.whole(layer.modalities[m].context, layer.heads)]
            if bool(w.ok.any())
        ]
        b, n, width = own.kv.shape[0], self.modality.context, own.kv.shape[-1]
        self.fixed = sum(w.kv.shape[2] for w in windows)
        # keys and values [B, 2, H, slots, c]: the others' slots, then the stream's; head-major,
        # so that attention reads each head's keys contiguously (faster than token-major on CPU)
        self.window = own.kv.new_empty(b, 2, layer.heads, self.fixed + n, width // (2 * layer.heads))
        ok = torch.ones(b, self.fixed + n, dtype=torch.bool, device=own.kv.device)
        if windows:
            self._put(0, torch.cat([w.kv[:, 0] for w in windows], dim=1))
            ok[:, : self.fixed] = torch.cat([w.ok[:, 0].expand(b, -1) for w in windows], dim=1)
        self.ok = None if bool(ok.all()) else ok[:, None, None]  # [B, 1, 1, fixed + n]
        self.length = own.kv.shape[1]  # the stream's tokens in kv and inv_std
        self.kv = torch.cat([own.kv, own.kv.new_empty(b, capacity, width)], dim=1)
        self.inv_std = torch.cat([own.inv_std, own.inv_std.new_empty(b, capacity, n)], dim=1)

    def __call__(self, x: Tensor) -> Tensor:
        """The stream's new token x [B, 1, D] through the layer: remembered, and updated when steered."""
        layer = self.layer
        u = layer.proj[self.stream](x)
        kv, inv_std = layer.factored(u, self.terms)
        self.kv[:, self.length], self.inv_std[:, self.length] = kv[:, 0], inv_std[:, 0]
        self.length += 1
        m = min(self.length, self.modality.context)
        self._put(self.fixed, newest_slots(self.kv[:, : self.length], self.inv_std[:, : self.length], self.slot, m))
        if not self.modality.steered:
            return x
        h = u + self.first_recency  # its recency rank in its own window is 0
        q = layer.query(layer.ln1(h)).unflatten(-1, (layer.heads, -1)).transpose(1, 2)  # [B, H, 1, c]
        k, v = self.window[:, 0, :, : self.fixed + m], self.window[:, 1, :, : self.fixed + m]
        ok = None if self.ok is None else self.ok[..., : self.fixed + m]
        attended = attention(q, k, v, ok).transpose(1, 2).flatten(2) + self.value_bias
        return x + layer.gated_update(self.stream, layer.finish(h, attended))

    def _put(self, start: int, slots: Tensor) -> None:
        """Write window slots [B, n, 2d] (keys, then values, each head by head) from ``start`` on."""
        by_head = slots.unflatten(-1, (2, self.window.shape[2], -1)).permute(0, 2, 3, 1, 4)  # [B, 2, H, n, c]
        self.window[:, :, :, start : start + slots.shape[1]] = by_head

    def memory(self, steps: Tensor) -> Memory:
        """The layer's memory of the stream after the decoded tokens at ``steps`` [B, n]."""
        valid = torch.ones(self.kv.shape[0], self.length, dtype=torch.bool, device=self.kv.device)
        tokens = (self.kv[:, : self.length], self.inv_std[:, : self.length], torch.cat([self.steps, steps], 1), valid)
        return Memory(*tokens, self.slot).last(self.modality.context)


class Decoder:
    """Stream ``stream`` of ``session`` (token ids, fed at least once) decoded one token per step.

    The tokens go at the steps after the session's last committed one, one each. While the
    decoder is open the session refuses :meth:`Session.step`; :meth:`close` gives the tokens
    back to it. The session must have no ``feed`` or ``gathered`` streams and no ``copies``,
    must output the stream, and must not drop it; the stream's component must have no patch
    positions.

    Args:
        session: a committed session. stream: the stream to decode.
        capacity: the most tokens this decoder takes.
    """

    @torch.inference_mode()
    def __init__(self, session: Session, stream: str, capacity: int):
        model = session.model
        if stream not in model.components:
            raise ValueError(f"no stream {stream!r}; the model has {sorted(model.components)}")
        component = model.components[stream]
        problems = {
            "its component takes embeddings or has patch positions": component.tokens is None
            or component.patches is not None,
            "the session has a feed or gathered streams": session.feed is not None or bool(session.gathered),
            "the session does not output it": session.outputs is not None and stream not in session.outputs,
            "the session drops it": stream in session.drop and bool(session.drop[stream].any()),
            "the session holds copies of a batch (its lower blocks cache the first copy only)": session.copies > 1,
            "the session has not been fed it yet": stream not in session.kv,
            "another decoder holds the session": session.decoder is not None,
            "capacity must be >= 1": capacity < 1,
        }
        wrong = [why for why, bad in problems.items() if bad]
        if wrong:
            raise ValueError(f"cannot decode {stream!r}: {'; '.join(wrong)}")
        self.session, self.stream, self.capacity, self.count = session, stream, capacity, 0
        self.component, self.positions = component, model.positions[stream]
        b, device = session.batch_size, session.device
        tail, keys = session.tails[stream], session.keys[stream]
        self.first_step = session.last_step + 1
        new = torch.arange(capacity, device=device)
        self.cos, self.sin = rotary(tail.tokens[:, None] + new, component.width // component.heads)
        # Token i sees the cached keys still visible and the decoded tokens 0..i, those of a
        # segment above reach[i] when the component has a context. Kept per key, not per (token,
        # key) pair, so that memory grows with the capacity, not its square.
        self.visible = torch.cat([keys.valid, keys.valid.new_ones(b, capacity)], dim=1)  # [B, S + capacity]
        self.segment = self.reach = None
        unmasked = keys.valid.all(1, keepdim=True).expand(-1, capacity)  # does token i see every key it has?
        if component.context is not None:
            self.segment = torch.cat([keys.segment, tail.segments[:, None] + new], dim=1)  # [B, S + capacity]
            self.reach = tail.segments[:, None] + new - component.context  # [B, capacity]
            unmasked = unmasked & (self.segment.cummin(1).values[:, keys.shape[1] :] > self.reach)
        self.unmasked = unmasked.all(0).tolist()
        self.kv = list(session.kv[stream])
        layers = zip(model.gats.layers, session.memory, strict=True)
        self.layers = [_Layer(layer, memory, stream, capacity) for layer, memory in layers]
        session.decoder = self

    @torch.inference_mode()
    def step(self, tokens: Tensor) -> Tensor:
        """Feed tokens [B, 1] (ids) at the next step; returns their final hidden states [B, 1, D]."""
        if self.session.decoder is not self:
            raise ValueError("this decoder is closed")
        if tokens.shape != (self.session.batch_size, 1):
            raise ValueError(f"a decoder step takes tokens [{self.session.batch_size}, 1], got {tuple(tokens.shape)}")
        if self.count == self.capacity:
            raise ValueError(f"this decoder is full: it takes {self.capacity} tokens")
        i = self.count
        context = AttentionContext(self.cos[:, :, i : i + 1], self.sin[:, :, i : i + 1], self._allowed(i))
        x, done = self.component.embed(tokens), 0
        for layer, upto in zip(self.layers, self.positions, strict=True):
            x, done = self._blocks(x, context, done, upto), upto
            x = layer(x)
        x = self._blocks(x, context, done, self.component.depth)
        self.count += 1
        return self.component.norm(x)

    def _allowed(self, i: int) -> Tensor | None:
        """Token i's attention mask [B, 1, 1, S + i + 1] over the keys it has; None when it sees them all."""
        if self.unmasked[i]:
            return None
        n = self.session.keys[self.stream].shape[1] + i + 1
        allowed = self.visible[:, :n]
        if self.segment is not None:
            allowed = allowed & (self.segment[:, :n] > self.reach[:, i : i + 1])
        return allowed[:, None, None]

    def _blocks(self, x: Tensor, context: AttentionContext, start: int, stop: int) -> Tensor:
        for block in range(start, stop):
            x, self.kv[block] = self.component.blocks[block](x, context, self.kv[block])
        return x

    @torch.inference_mode()
    def close(self) -> None:
        """Hand the decoded tokens back to the session (its caches, tails, GATS memory and last
        step, as if it had stepped them) and release it."""
        session, m, n = self.session, self.stream, self.count
        if session.decoder is not self:
            return
        session.decoder = None
        if n == 0:
            return
        steps = self.first_step + torch.arange(n, device=session.device)
        layout = StreamLayout.build(session.batch_size, n, steps, after=session.tails[m], device=session.device)
        session.tails[m] = layout.tail(session.tails[m])
        session.keep(m, session.keys[m].cat(layout), self.kv)
        session.memory = [
            {**memory, m: layer.memory(layout.steps)} for memory, layer in zip(session.memory, self.layers, strict=True)
        ]
        session.last_step = self.first_step + n - 1
        session.below = {}
