"""Interleaving GATS with component transformers (paper section 2.2) and streaming them.

:func:`placement` puts GATS layers between component blocks proportionally. :class:`Composite`
runs M components block by block; when every component has reached GATS layer k, the layer runs
on their current activations and writes steered updates back. :class:`Session` does the same one
step at a time with bounded caches: each component's KV cache (trimmed to its context when it has
one) and, per GATS layer and modality, the last N_m gatherable activations.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import fields, replace

import torch
from torch import Tensor, nn

from gats_mm.core.gats import GATS, Memory, layouts_for
from gats_mm.core.streams import StreamLayout, StreamTail, as_batch
from gats_mm.core.transformer import KV, AttentionContext

GATHERED = ":gathered"  # key suffix of a stream's activations as the last GATS layer gathers them
# feed(xs, seen) -> xs: called after the last GATS layer with the streams' activations after it
# and ``seen``, those the layer gathered (before it); what it returns runs through the blocks above
Feed = Callable[[dict[str, Tensor], Mapping[str, Tensor]], dict[str, Tensor]]
# a stream's new tokens below its first GATS layer: their activations there [B / copies, T_m, D_m]
# and the keys and values of the blocks they ran through (see Composite.interleave)
Below = tuple[Tensor, list[KV]]


def placement(K: int, L: int, mode: str = "paper") -> list[int]:
    """After which block of an L-block component each of K GATS layers runs (1-based; 0 = on
    the embeddings, before block 1).

    ``"paper"``: l_k = min(max(1, floor(k L / K)), L - 1), equation (4) as printed:
    placement(4, 12) == [3, 6, 9, 11]. ``"even"``: floor(k L / (K + 1)) in the same bounds, which
    reproduces the paper's Figure 5 (6, 4 and 2 blocks, one GATS layer: after blocks 3, 2, 1).
    A one-block component gets 0 for every layer.
    """
    if K < 1 or L < 1:
        raise ValueError(f"placement needs K >= 1 GATS layers and L >= 1 blocks, got K={K}, L={L}")
    if mode not in ("paper", "even"):
        raise ValueError(f"placement mode must be 'paper' or 'even', got {mode!r}")
    if L == 1:
        return [0] * K
    denominator = K if mode == "paper" else K + 1
    return [min(max(1, k * L // denominator), L - 1) for k in range(1, K + 1)]


class Composite(nn.Module):
    """Component transformers joined by one GATS (section 2.2).

    Args:
        components: {name: component}, one per GATS modality, each with ``width``, ``depth``,
            ``embed``, ``attention_context``, ``blocks`` and ``norm`` (a :class:`Transformer`).
        gats: the GATS module.
        placement: ``"paper"`` or ``"even"`` (see :func:`placement`), or {name: [l_1..l_K]}.
        frozen: names of components whose parameters are frozen here, once, at construction.
    """

    def __init__(
        self,
        components: Mapping[str, nn.Module],
        gats: GATS,
        placement: str | Mapping[str, Sequence[int]] = "paper",
        frozen: Sequence[str] = (),
    ):
        super().__init__()
        if set(components) != set(gats.modalities):
            raise ValueError(f"components {sorted(components)} do not match GATS modalities {sorted(gats.modalities)}")
        for name, comp in components.items():
            if comp.width != gats.modalities[name].width:
                raise ValueError(
                    f"{name}: component width {comp.width} != GATS modality width {gats.modalities[name].width}"
                )
        self.components = nn.ModuleDict(components)
        self.gats = gats
        self.positions = {
            name: _positions(placement, name, gats.depth, comp.depth) for name, comp in components.items()
        }
        unknown = set(frozen) - set(components)
        if unknown:
            raise ValueError(f"cannot freeze unknown components {sorted(unknown)}")
        for name in frozen:
            self.components[name].requires_grad_(False)
            assert not any(p.requires_grad for p in self.components[name].parameters())

    def forward(
        self,
        inputs: Mapping[str, Tensor],
        steps: Mapping[str, Tensor] | None = None,
        mask: Mapping[str, Tensor] | None = None,
        drop: Mapping[str, Tensor] | None = None,
        outputs: Collection[str] | None = None,
        gathered: Collection[str] = (),
        feed: Feed | None = None,
    ) -> dict[str, Tensor]:
        """Parallel forward (training).

        inputs: {name: ids [B, T_m] or embeddings [B, T_m, D_m]} for any subset of the streams;
        steps: {name: [T_m] or [B, T_m]} (default one step per token); mask: {name: [B, T_m]},
        True for real tokens; drop: {name: [B] bool}, remove the modality from a sample's gathers;
        outputs: the streams whose final hidden states are wanted (default all; see
        :meth:`interleave`); gathered: streams whose activations as the last GATS layer gathers
        them are wanted too; feed: see :data:`Feed` (the agent's keypoint). Returns {name: final
        hidden states [B, T_m, D_m]}, zero at padding, and {name + GATHERED: those activations
        [B, T_m, D_m]} for the ``gathered`` streams.
        """
        _batch_size(inputs, self.components)  # one batch size, known streams
        layouts = layouts_for(inputs, steps, mask)
        contexts = {m: self.components[m].attention_context(lay, lay) for m, lay in layouts.items()}
        return self.interleave(inputs, layouts, contexts, drop, outputs=outputs, gathered=gathered, feed=feed)[0]

    def session(
        self,
        batch_size: int,
        drop: Mapping[str, Tensor] | None = None,
        outputs: Collection[str] | None = None,
        copies: int = 1,
        feed: Feed | None = None,
        gathered: Collection[str] = (),
    ) -> Session:
        """A streaming session for ``batch_size`` samples; ``drop`` ({name: [B] bool}),
        ``outputs`` (the streams whose final hidden states are wanted), ``gathered`` (those
        whose activations as the last GATS layer gathers them are wanted, as in :meth:`forward`)
        and ``feed`` (:data:`Feed`) hold for the whole session (e.g. the unconditional half of a
        classifier-free-guidance batch); ``copies``: see :class:`Session`."""
        return Session(self, batch_size, drop, outputs, copies, feed, gathered)

    def interleave(
        self,
        inputs: Mapping[str, Tensor],
        layouts: Mapping[str, StreamLayout],
        contexts: Mapping[str, AttentionContext],
        drop: Mapping[str, Tensor] | None = None,
        past: Mapping[str, list[KV]] | None = None,
        memory: Sequence[Mapping[str, Memory]] | None = None,
        outputs: Collection[str] | None = None,
        copies: int = 1,
        gathered: Collection[str] = (),
        feed: Feed | None = None,
        below: Mapping[str, Below] | None = None,
        remember: bool = True,
    ) -> tuple[dict[str, Tensor], dict[str, list[KV]], list[dict[str, Memory] | None]]:
        """Run new tokens of the given streams through components and GATS, block by block.

        ``past`` holds each component's cached keys and values per block, ``memory`` each GATS
        layer's gatherable tokens; both None for a parallel forward. A stream left out of
        ``outputs`` (default: every stream is in) stops after the block its last GATS layer
        reads: the blocks above would feed nothing (an agent's vision model only informs GATS).
        ``copies`` > 1 says the batch is that many copies of its first B / copies samples, which
        only GATS can tell apart (by ``drop``): the blocks below each stream's first GATS layer
        then run on the first copy alone, and their keys and values, cached and returned, are the
        first copy's. ``feed`` (:data:`Feed`) runs between the last GATS layer and the blocks above.
        ``below`` ({name: :data:`Below`}, from :meth:`below_gats`) gives streams whose embedding and
        lower blocks have already run on these tokens; they are not run again.

        Work whose result nothing reads is skipped (:func:`needed`): in a parallel forward, or in
        a session step that will not be kept (``remember=False``), a stream's blocks and steered
        updates run only where they feed ``outputs`` or ``gathered``, and a GATS layer that steers
        nothing they need does not run (a finder reading a camera at the last GATS layer). The
        memory returned is then None for such a layer, and the keys and values are those of the
        blocks that ran.

        Returns the final hidden states of the ``outputs`` streams (and, under name + GATHERED,
        the ``gathered`` streams' activations as the last GATS layer gathers them), the keys and
        values to cache, and the GATS memory to keep (None per layer for a parallel forward).
        """
        xs, kv, done = {}, {}, {}
        for m, x in inputs.items():
            if below is not None and m in below:
                h, kv_below = below[m]
            else:
                h, kv_below = self.below_gats(m, x, layouts[m], contexts[m], past.get(m) if past else None, copies)
            xs[m], kv[m] = (h if copies == 1 else h.repeat(copies, 1, 1)), list(kv_below)
            done[m] = self.positions[m][0]

        def advance(m: str, upto: int) -> None:
            for block in range(done[m], upto):
                cached = past[m][block] if past and m in past else None
                xs[m], kv_block = self.components[m].blocks[block](xs[m], contexts[m], cached)
                kv[m].append(kv_block)
            done[m] = upto

        remember = remember and memory is not None
        wanted = needed(self.gats, set(xs), outputs, gathered, everything=remember or feed is not None)
        next_memory, final = [], {}
        for k, (layer, (reads, steers)) in enumerate(zip(self.gats.layers, wanted, strict=True)):
            xs = {m: x for m, x in xs.items() if m in reads}
            for m in xs:
                advance(m, self.positions[m][k])
            if k == len(self.gats.layers) - 1:
                seen = dict(xs)
                final |= {m + GATHERED: xs[m] for m in gathered if m in xs}
            if remember or steers:
                unused = set(xs) - steers  # nothing reads their updates
                xs, layer_memory = layer.run(xs, layouts, drop, None if memory is None else memory[k], unused)
                next_memory.append(layer_memory)
            else:
                next_memory.append(None)
        if feed is not None:
            xs = feed(xs, seen)
        for m in xs:
            if outputs is None or m in outputs:
                advance(m, self.components[m].depth)
                final[m] = self.components[m].norm(xs[m]).masked_fill(~layouts[m].valid[..., None], 0.0)
        return final, kv, next_memory

    def below_gats(
        self, m: str, x: Tensor, layout: StreamLayout, context: AttentionContext, past: list[KV] | None, copies: int
    ) -> Below:
        """Stream m's new tokens x through its embedding and the blocks below its first GATS
        layer, on the first of ``copies`` equal copies of the batch (see :meth:`interleave`).
        Returns the activations [B / copies, T_m, D_m] and those blocks' keys and values [B / copies, ...]."""
        n = x.shape[0] // copies
        component = self.components[m]
        h = component.embed(x[:n], _first(layout, n))
        context, kv = _first(context, n), []
        for block in range(self.positions[m][0]):
            h, kv_block = component.blocks[block](h, context, None if past is None else past[block])
            kv.append(kv_block)
        return h, kv


class Session:
    """Streaming inference over a :class:`Composite`: feed steps as they arrive.

    ``step`` runs only the new tokens, against each component's KV cache and each GATS layer's
    memory, and returns their final hidden states; concatenated, these equal the parallel
    forward over the same tokens and steps. Every call must come after the last committed one
    (its steps are larger). ``commit=False`` evaluates a step without keeping it (MaskGIT re-runs
    an image step many times over one cached prompt). Caches are bounded: a component with a
    context of C steps keeps only its last C steps, and GATS keeps N_m tokens per modality, so
    per-step cost does not grow with the episode when every component has a context.
    Run it under ``torch.inference_mode()`` unless you need gradients.

    ``copies`` > 1 declares the batch to be that many copies of its first B / copies samples,
    told apart only by ``drop`` (classifier-free guidance: the same inputs with the condition
    kept and dropped). Every call must then feed equal copies (checked); the blocks below each
    stream's first GATS layer run once per copy group, not per row (see
    :meth:`Composite.interleave`), and the results are those of running every row.
    """

    def __init__(
        self,
        model: Composite,
        batch_size: int,
        drop: Mapping[str, Tensor] | None = None,
        outputs: Collection[str] | None = None,
        copies: int = 1,
        feed: Feed | None = None,
        gathered: Collection[str] = (),
    ):
        if copies < 1 or batch_size % copies:
            raise ValueError(f"copies must be >= 1 and divide the batch size {batch_size}, got {copies}")
        self.model = model
        self.outputs, self.feed, self.gathered = outputs, feed, tuple(gathered)
        self.batch_size, self.copies = batch_size, copies
        self.device = next(model.parameters()).device
        self.drop = {m: torch.as_tensor(d, device=self.device).bool() for m, d in (drop or {}).items()}
        unknown = set(self.drop) - set(model.components)
        if unknown:
            raise ValueError(f"cannot drop unknown streams {sorted(unknown)}")
        self.tails = {m: StreamTail.empty(batch_size, self.device) for m in model.components}
        self.keys: dict[str, StreamLayout] = {}
        self.kv: dict[str, list[KV]] = {}
        self.memory: list[dict[str, Memory]] = [{} for _ in model.gats.layers]
        self.last_step: int | None = None
        self.below: dict[str, Below] = {}  # the last call's streams below their first GATS layer
        self.decoder = None  # the gats_mm.core.decoding.Decoder that holds a stream, while one does

    def step(
        self,
        inputs: Mapping[str, Tensor],
        step: int | None = None,
        steps: Mapping[str, Tensor] | None = None,
        mask: Mapping[str, Tensor] | None = None,
        commit: bool = True,
        below: Mapping[str, Below] | None = None,
    ) -> dict[str, Tensor]:
        """Feed new tokens: inputs {name: ids [B, n_m] or embeddings [B, n_m, D_m]}, all at
        ``step``, or at ``steps`` ({name: [n_m] or [B, n_m]}) for a chunk of several steps.
        Returns {name: final hidden states [B, n_m, D_m]} of the session's ``outputs`` streams
        and {name + GATHERED: activations [B, n_m, D_m]} of its ``gathered`` streams fed here.

        ``below`` ({name: :data:`Below`}) hands over what another session's :attr:`below` holds
        for the same tokens where nothing earlier is in view below the first GATS layer (a
        component of context 1 fed one step, whose rotary phases differ only by an offset):
        those streams' embedding and lower blocks do not run again. After the call,
        :attr:`below` holds every fed stream's."""
        if self.decoder is not None:
            raise ValueError(f"a Decoder holds stream {self.decoder.stream!r} of this session: close() it first")
        if (step is None) == (steps is None):
            raise ValueError("give exactly one of step= (all tokens at one step) or steps= (per stream)")
        if not inputs:
            raise ValueError("step() needs at least one stream's tokens")
        batch = _batch_size(inputs, self.model.components)
        if batch != self.batch_size:
            raise ValueError(f"this session holds {self.batch_size} samples, got a batch of {batch}")
        mask = mask or {}
        layouts, keys, contexts = {}, {}, {}
        for m, x in inputs.items():
            s = torch.full((x.shape[1],), step, dtype=torch.long) if step is not None else steps.get(m)
            if s is None:
                raise ValueError(f"{m}: no steps given")
            self._check_copies(m, x, s, mask.get(m))
            lay = StreamLayout.build(
                self.batch_size, x.shape[1], s, mask.get(m), after=self.tails[m], device=self.device, name=m
            )
            fed = lay.steps[lay.valid]
            if self.last_step is not None and fed.numel() and int(fed.min()) <= self.last_step:
                raise ValueError(f"{m}: steps must come after the last committed step {self.last_step}")
            layouts[m] = lay
            keys[m] = self.keys[m].cat(lay) if m in self.keys else lay
            contexts[m] = self.model.components[m].attention_context(lay, keys[m])
        given = below or {}
        for m, (h, _) in given.items():
            if m not in inputs or h.shape[:2] != (self.batch_size // self.copies, inputs[m].shape[1]):
                raise ValueError(f"{m}: below must hold the first copy of the tokens fed here")
        self.below = dict(given)
        for m, x in inputs.items():
            if m not in given:
                self.below[m] = self.model.below_gats(m, x, layouts[m], contexts[m], self.kv.get(m), self.copies)
        out, kv, memory = self.model.interleave(
            inputs,
            layouts,
            contexts,
            self.drop,
            self.kv,
            self.memory,
            self.outputs,
            self.copies,
            self.gathered,
            self.feed,
            self.below,
            commit,
        )
        if commit:
            for m, lay in layouts.items():
                self.tails[m] = lay.tail(self.tails[m])
                self.keep(m, keys[m], kv[m])
            self.memory = memory
            fed = torch.cat([lay.steps[lay.valid] for lay in layouts.values()])
            if fed.numel():
                self.last_step = int(fed.max())
        return out

    def keep(self, m: str, keys: StreamLayout, kv: list[KV]) -> None:
        """Cache stream m's keys (their layout) and per-block keys and values, those a future
        query may still attend to (:meth:`_still_visible`); its tail must already be updated."""
        keep = self._still_visible(m, keys)
        if bool(keep.all()):  # nothing to evict (a caption under its context): no copy
            self.keys[m], self.kv[m] = keys, kv
        else:
            self.keys[m] = keys.select(keep)
            self.kv[m] = [(k[:, :, keep], v[:, :, keep]) for k, v in kv]

    def _check_copies(self, m: str, x: Tensor, steps: Tensor, mask: Tensor | None) -> None:
        """Raise unless stream m's inputs, steps ([T] or [B, T]) and mask are equal copies."""
        if self.copies == 1:
            return
        for name, t in (("inputs", x), ("steps", steps), ("mask", mask)):
            if (
                t is not None
                and t.dim() >= 2
                and not bool((t.unflatten(0, (self.copies, -1)) == t[: len(t) // self.copies]).all())
            ):
                raise ValueError(
                    f"{m}: this session holds {self.copies} equal copies of a batch, but the {name} differ"
                )

    def _still_visible(self, m: str, keys: StreamLayout) -> Tensor:
        """[S] bool: cached key columns a future query of stream m may still attend to."""
        keep = keys.valid
        context = self.model.components[m].context
        if context is not None:
            keep = keep & (keys.segment > self.tails[m].segments[:, None] - context)
        return keep.any(dim=0)

    def cache_size(self) -> dict[str, int]:
        """Cached key columns per component (what bounded contexts keep bounded)."""
        return {m: lay.shape[1] for m, lay in self.keys.items()}


def needed(
    gats: GATS, streams: set[str], outputs: Collection[str] | None, gathered: Collection[str], *, everything: bool
) -> list[tuple[set[str], set[str]]]:
    """Per GATS layer of :meth:`Composite.interleave`: the fed streams whose activations it reads
    and the steered ones whose updates are read. Found from the top down: above the last layer,
    the ``outputs`` (every stream when None); at a layer, the updates of the steered streams
    read above it, and the input of every stream when it steers any (each may be gathered),
    else of those read above it alone, with the ``gathered`` at the last layer. ``everything``
    (the layers' memory is kept, or a feed reads what the last layer saw): every layer reads
    every stream, and only the last layer's updates of streams outside ``outputs`` go unread."""
    above = set(streams) if outputs is None else streams & set(outputs)
    wanted = []
    for k, layer in reversed(list(enumerate(gats.layers))):
        steers = {m for m in above if layer.modalities[m].steered}
        reads = set(streams) if steers or everything else set(above)
        if k == len(gats.layers) - 1:
            reads |= streams & set(gathered)
        wanted.append((reads, steers))
        above = reads
    return wanted[::-1]


def _positions(spec: str | Mapping[str, Sequence[int]], name: str, k: int, depth: int) -> list[int]:
    if isinstance(spec, str):
        return placement(k, depth, spec)
    positions = list(spec[name])
    if len(positions) != k or any(not 0 <= p <= depth for p in positions) or positions != sorted(positions):
        raise ValueError(f"{name}: placement {positions} must be {k} non-decreasing block indices in [0, {depth}]")
    return positions


def _first(rows: StreamLayout | AttentionContext, n: int) -> StreamLayout | AttentionContext:
    """The first n samples of a layout or attention context (every field is batch-first)."""
    if all(f is None or f.shape[0] == n for f in (getattr(rows, k.name) for k in fields(rows))):
        return rows
    return replace(
        rows, **{k.name: getattr(rows, k.name)[:n] for k in fields(rows) if getattr(rows, k.name) is not None}
    )


def _batch_size(inputs: Mapping[str, Tensor], components: Mapping[str, nn.Module]) -> int:
    unknown = set(inputs) - set(components)
    if unknown:
        raise ValueError(f"no component for streams {sorted(unknown)}; the model has {sorted(components)}")
    sizes = {as_batch(x, m) for m, x in inputs.items()}
    if len(sizes) != 1:
        raise ValueError(f"all streams must have the same batch size, got {sorted(sizes)}")
    return sizes.pop()
