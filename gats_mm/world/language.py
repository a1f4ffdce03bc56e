"""The world's language: captions and their parser, agent instructions, and the text corpus.

Every sentence a model reads or writes comes from this grammar. Captions begin "An image of"
and state each block's colour, shape and 3 x 3 grid cell, so a caption fully determines its
scene's ``Scene.summary()``; some templates add true spatial relations between pairs of blocks.
Instructions cover the five Language-Table task families (paper section 4.1, after Lynch et al.
2022): block to block, block to an absolute location, block to a relative location, block to a
side of another block, and separating two blocks.

The parsers read back everything the grammar writes, tolerate case and whitespace, and raise
``ParseError`` naming the part they could not read. Every phrase table below is built through
``_table``, which rejects a surface form with two meanings, and the parsers match the longest
phrase first: that is what keeps each sentence's reading unique (``docs/language.md``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from gats_mm.world.description import CELL_NAMES, CELLS, COLORS, MAX_BLOCKS, Block, Scene
from gats_mm.world.splits import SPLIT_IDS, split_scene


class ParseError(ValueError):
    """A sentence the grammar cannot have written; the message names the part it could not read."""


# ---- words -------------------------------------------------------------------------------------
# Synonyms are chosen so that no form means two things: "block" is not a synonym of cube (every
# block is a block), and "left"/"right" alone never name a cell (the top left cell is on the left too).
SHAPE_WORDS = {
    "cube": ("cube", "square"),
    "star": ("star",),
    "moon": ("moon", "crescent"),
    "pentagon": ("pentagon",),
    "triangle": ("triangle",),
    "circle": ("circle", "disc"),
}
CELL_WORDS = {
    "top left": ("top left", "upper left"),
    "top center": ("top center", "top middle"),
    "top right": ("top right", "upper right"),
    "middle left": ("middle left", "center left"),
    "center": ("center", "middle"),
    "middle right": ("middle right", "center right"),
    "bottom left": ("bottom left", "lower left"),
    "bottom center": ("bottom center", "bottom middle"),
    "bottom right": ("bottom right", "lower right"),
}
CORNERS = frozenset({"top left", "top right", "bottom left", "bottom right"})
ROW_COLUMN = {name: (r, c) for r, row in enumerate(CELLS) for c, name in enumerate(row)}
NUMBER_WORDS = ("one", "two", "three", "four", "five", "six", "seven", "eight")
# Relations between two blocks, named by where the first lies from the second.
RELATION_WORDS = {
    "left of": ("left of", "to the left of"),
    "right of": ("right of", "to the right of"),
    "above": ("above",),
    "below": ("below",),
}

# What each colour and each shape is like, said right after its word in some of the language
# model's texts (never in a caption a model is trained on or scored by). With every colour x shape
# combination in its text, nothing that follows a colour or shape word in a caption depends on it,
# and a causal LM keeps at a token what predicts the very next one: each trait's first token is its
# own (a word of the shipped tokenizer's, or a piece no other trait starts with), so the LM's state
# at the colour or shape word itself must tell them apart (docs/shapes.md).
SHAPE_TRAITS = {
    "cube": "four-sided",
    "star": "ten-sided",
    "moon": "two-horned",
    "pentagon": "five-sided",
    "triangle": "three-sided",
    "circle": "one-edged",
}
COLOUR_TRAITS = {
    "red": "fire-coloured",
    "orange": "carrot-coloured",
    "yellow": "lemon-coloured",
    "green": "sprout-coloured",
    "blue": "sea-coloured",
    "purple": "plum-coloured",
}

# ---- captions ----------------------------------------------------------------------------------
# A template is a structure (how blocks are listed) times a region style (how a cell is said).
STRUCTURES = ("list", "count", "relation")
REGION_STYLES = ("in", "at", "comma")
TEMPLATES = tuple(f"{structure}/{style}" for structure in STRUCTURES for style in REGION_STYLES)


def _pick(rng: np.random.Generator, options: tuple[str, ...]) -> str:
    return options[int(rng.integers(len(options)))]


def article(color: str) -> str:
    """The indefinite article before a colour word: "an orange", "a red"."""
    return "an" if color[0] in "aeiou" else "a"


def _place(cell: str, rng: np.random.Generator, corner: bool) -> str:
    """A spoken form of a cell; corners may say "corner" ("top left corner")."""
    return _pick(rng, CELL_WORDS[cell]) + (" corner" if corner and cell in CORNERS else "")


def _region(cell: str, style: str, rng: np.random.Generator) -> str:
    if style == "in":
        return f" in the {_place(cell, rng, corner=True)}"
    if style == "at":
        return f" at the {_place(cell, rng, corner=False)}"
    return f", {_place(cell, rng, corner=False)}"


def relation(a: Block, b: Block) -> str:
    """Where block ``a`` lies from block ``b`` along the axis they differ most in: "left of",
    "right of", "above" or "below". True of the positions by construction, and never
    contradicted by the cells (a block left of another is never in a column to its right)."""
    dx, dy = b.x - a.x, b.y - a.y
    if abs(dx) >= abs(dy):
        return "left of" if dx > 0 else "right of"
    return "below" if dy > 0 else "above"


def _reading_order(block: Block) -> tuple:
    row, column = ROW_COLUMN[block.cell]
    return (row, column, -block.y, block.x)


def caption(scene: Scene, rng: np.random.Generator, template: str | None = None, traits: float = 0.0) -> str:
    """A caption of ``scene``, e.g. "An image of a red star in the top left corner and a blue moon
    at the center." Blocks come in reading order (top row first, left to right); ``template``
    (one of ``TEMPLATES``) is drawn from ``rng`` when not given, and so are the synonyms.

    - ``list``: "a red star in the top left corner, a blue moon ... and a green cube ..."
    - ``count``: "three blocks: a red star ..., ..."
    - ``relation``: consecutive blocks in pairs, either way round, "a red star in the top left
      corner, left of a blue moon in the top right corner, ..." (``relation(first, second)``)

    Region styles: ``in`` "in the top left corner", ``at`` "at the top left", ``comma`` ", top left".

    ``traits``: the probability that a block's colour word is followed by its ``COLOUR_TRAITS``
    word, and, drawn apart, its shape word by its ``SHAPE_TRAITS`` one ("a red fire-coloured star
    ten-sided in the top left corner"), for the language model's corpus only: such a text is no
    caption, and ``parse`` refuses it. At 0 (the default) no extra random number is drawn, so
    every caption is what it was.
    """
    if not 1 <= len(scene.blocks) <= MAX_BLOCKS:
        raise ValueError(f"a caption describes 1 to {MAX_BLOCKS} blocks, got {len(scene.blocks)}")
    template = template or TEMPLATES[int(rng.integers(len(TEMPLATES)))]
    if template not in TEMPLATES:
        raise ValueError(f"unknown caption template {template!r}; known: {', '.join(TEMPLATES)}")
    structure, style = template.split("/")
    blocks = sorted(scene.blocks, key=_reading_order)

    def located(b: Block) -> str:
        shape = _pick(rng, SHAPE_WORDS[b.shape])
        traited = ((SHAPE_TRAITS, b.shape), (COLOUR_TRAITS, b.color))  # shape first, then colour
        shape_trait, colour_trait = ([table[key]] if traits and rng.random() < traits else [] for table, key in traited)
        words = [b.color, *colour_trait, shape, *shape_trait]
        return f"{article(b.color)} {' '.join(words)}{_region(b.cell, style, rng)}"

    if structure == "relation":
        items = []
        for pair in zip(blocks[::2], blocks[1::2], strict=False):
            # Either order, so that all four relations are said (reading order alone favours "above").
            first, second = pair if rng.random() < 0.5 else pair[::-1]
            items.append(f"{located(first)}, {_pick(rng, RELATION_WORDS[relation(first, second)])} {located(second)}")
        if len(blocks) % 2:
            items.append(located(blocks[-1]))
    else:
        items = [located(b) for b in blocks]
    body = items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]
    if structure == "count":
        n = len(blocks)
        body = f"{NUMBER_WORDS[n - 1]} {'block' if n == 1 else 'blocks'}: {body}"
    return f"An image of {body}."


# ---- instructions (paper section 4.1: Language-Table's five task families) --------------------
FAMILIES = (
    "block2block",  # push a block to another block
    "block2absolutelocation",  # push a block to a cell of the table
    "block2relativelocation",  # push a block in a direction
    "block2block_relative_location",  # push a block to a side of another block
    "separate_blocks",  # push two blocks apart
)
_PAIR_FAMILIES = frozenset({"block2block", "block2block_relative_location", "separate_blocks"})
DIRECTION_WORDS = {  # direction -> spoken forms
    "left": ("left", "to the left"),
    "right": ("right", "to the right"),
    "up": ("up", "upwards"),
    "down": ("down", "downwards"),
    "up left": ("up and to the left", "diagonally up and left"),
    "up right": ("up and to the right", "diagonally up and right"),
    "down left": ("down and to the left", "diagonally down and left"),
    "down right": ("down and to the right", "diagonally down and right"),
}
DIRECTION_STEPS = {  # direction -> (row, column) step on the grid
    "left": (0, -1),
    "right": (0, 1),
    "up": (-1, 0),
    "down": (1, 0),
    "up left": (-1, -1),
    "up right": (-1, 1),
    "down left": (1, -1),
    "down right": (1, 1),
}
SIDE_WORDS = {  # side of the reference block -> spoken forms
    "left": ("to the left of", "to the left side of"),
    "right": ("to the right of", "to the right side of"),
    "top": ("above", "to the top side of"),
    "bottom": ("below", "to the bottom side of"),
}
_SIDE_STEPS = {"left": (0, -1), "right": (0, 1), "top": (-1, 0), "bottom": (1, 0)}
_RELATION_SIDE = {"left of": "left", "right of": "right", "above": "top", "below": "bottom"}
# {a}, {b}: blocks ("red star"); {cell}: a location; {dir}: a direction; {side}: a side phrase.
INSTRUCTION_TEMPLATES = {
    "block2block": (
        "push the {a} to the {b}",
        "move the {a} next to the {b}",
        "slide the {a} towards the {b}",
        "push the {a} close to the {b}",
    ),
    "block2absolutelocation": (
        "move the {a} to the {cell}",
        "push the {a} to the {cell}",
        "slide the {a} into the {cell}",
    ),
    "block2relativelocation": ("push the {a} {dir}", "move the {a} {dir}", "slide the {a} {dir}"),
    "block2block_relative_location": (
        "put the {a} {side} the {b}",
        "move the {a} {side} the {b}",
        "push the {a} {side} the {b}",
    ),
    "separate_blocks": (
        "separate the {a} from the {b}",
        "push the {a} away from the {b}",
        "pull the {a} apart from the {b}",
        "push the {a} and the {b} apart",
    ),
}


@dataclass(frozen=True)
class Goal:
    """What an instruction asks: its family, the blocks it names as (colour, shape) in the order
    it names them, and its target: a cell (block2absolutelocation), a direction
    (block2relativelocation, a key of ``DIRECTION_WORDS``), a side of the second block
    (block2block_relative_location: left, right, top, bottom), else None."""

    family: str
    blocks: tuple[tuple[str, str], ...]
    target: str | None = None


@dataclass(frozen=True)
class Instruction:
    text: str
    goal: Goal


def _in_grid(cell: str, step: tuple[int, int]) -> bool:
    row, column = ROW_COLUMN[cell]
    return 0 <= row + step[0] <= 2 and 0 <= column + step[1] <= 2


def instruction(family: str, scene: Scene, rng: np.random.Generator, template: int | None = None) -> Instruction:
    """An instruction of ``family`` about ``scene``'s blocks; ``template`` indexes
    ``INSTRUCTION_TEMPLATES[family]`` (drawn from ``rng`` when None).

    Targets are chosen so that the task is neither done already nor off the table: an absolute
    location other than the block's cell; a direction that keeps the block on the grid (one cell
    on); a side of the reference block with a cell free on that side, other than the side the
    block already lies on. ``separate_blocks`` names the two closest blocks (far apart blocks are
    separated already)."""
    if family not in FAMILIES:
        raise ValueError(f"unknown task family {family!r}; known: {', '.join(FAMILIES)}")
    blocks = scene.blocks
    need = 2 if family in _PAIR_FAMILIES else 1
    if len(blocks) < need:
        raise ValueError(f"{family} needs {need} blocks, the scene has {len(blocks)}")
    if family == "separate_blocks":
        pairs = [(i, j) for i in range(len(blocks)) for j in range(i + 1, len(blocks))]
        i, j = min(pairs, key=lambda p: math.hypot(blocks[p[0]].x - blocks[p[1]].x, blocks[p[0]].y - blocks[p[1]].y))
        a, b = (blocks[i], blocks[j]) if rng.random() < 0.5 else (blocks[j], blocks[i])
    else:
        chosen = [blocks[k] for k in rng.choice(len(blocks), size=need, replace=False)]
        a, b = chosen[0], (chosen[1] if need == 2 else None)
    target, slots = None, {}
    if family == "block2absolutelocation":
        target = _pick(rng, tuple(c for c in CELL_NAMES if c != a.cell))
        slots["cell"] = _place(target, rng, corner=bool(rng.integers(2)))
    elif family == "block2relativelocation":
        target = _pick(rng, tuple(d for d, step in DIRECTION_STEPS.items() if _in_grid(a.cell, step)))
        slots["dir"] = _pick(rng, DIRECTION_WORDS[target])
    elif family == "block2block_relative_location":
        sides = [s for s, step in _SIDE_STEPS.items() if _in_grid(b.cell, step)]
        target = _pick(rng, tuple(s for s in sides if s != _RELATION_SIDE[relation(a, b)]) or tuple(sides))
        slots["side"] = _pick(rng, SIDE_WORDS[target])
    names = [(x.color, x.shape) for x in (a, b) if x is not None]
    slots |= {key: f"{c} {_pick(rng, SHAPE_WORDS[s])}" for key, (c, s) in zip("ab", names, strict=False)}
    templates = INSTRUCTION_TEMPLATES[family]
    index = int(rng.integers(len(templates))) if template is None else template
    return Instruction(templates[index].format(**slots), Goal(family, tuple(names), target))


# ---- parsing -----------------------------------------------------------------------------------
_TOKEN = re.compile(r"[a-z]+|[^\sa-z]")


def _tokens(phrase: str) -> tuple[str, ...]:
    return tuple(_TOKEN.findall(phrase))


def _table(entries) -> dict[tuple[str, ...], object]:
    """A phrase table keyed by token tuples; a form with two meanings is a grammar bug."""
    table: dict[tuple[str, ...], object] = {}
    for phrase, value in entries:
        key = _tokens(phrase)
        if table.setdefault(key, value) != value:
            raise AssertionError(f"ambiguous grammar: {phrase!r} means {table[key]!r} and {value!r}")
    return table


_COLORS = _table((c, c) for c in COLORS)
_SHAPES = _table((w, s) for s, words in SHAPE_WORDS.items() for w in words)
_PLACES = _table(
    [(w, c) for c, words in CELL_WORDS.items() for w in words]
    + [(f"{w} corner", c) for c in CORNERS for w in CELL_WORDS[c]]
)
_REGION_INTROS = _table([("in the", "in"), ("at the", "at"), (",", "comma")])
_ARTICLES = _table([("a", "a"), ("an", "an")])
_COUNTS = _table([(f"{w} {'block' if i == 0 else 'blocks'} :", i + 1) for i, w in enumerate(NUMBER_WORDS)])
_RELATIONS = _table((f", {w}", r) for r, words in RELATION_WORDS.items() for w in words)
_SEPARATORS = _table([(",", ","), ("and", "and"), (", and", "and")])
_VERBS = _table((v, v) for v in ("push", "move", "slide", "put", "pull", "separate"))
_TO_BLOCK = frozenset({"to", "towards", "next to", "close to"})  # prefixes of block2block targets
_TO_PLACE = frozenset({"to", "into"})  # prefixes of block2absolutelocation targets
_TAILS = _table(
    [(p, ("to", p)) for p in sorted(_TO_BLOCK | _TO_PLACE)]
    + [(w, ("dir", d)) for d, words in DIRECTION_WORDS.items() for w in words]
    + [(w, ("side", s)) for s, words in SIDE_WORDS.items() for w in words]
    + [("and", ("and", None)), ("away from", ("from", None)), ("apart from", ("from", None))]
)


class _Reader:
    """Tokens of a normalised sentence (lower case, single spaces) and a cursor over them."""

    def __init__(self, text: str, what: str):
        self.text = " ".join(text.lower().split())
        self.what = what
        found = list(_TOKEN.finditer(self.text))
        self.words = tuple(m.group() for m in found)
        self.starts = [m.start() for m in found]
        self.pos = 0

    def peek(self, table: dict) -> bool:
        return any(self.words[self.pos : self.pos + len(key)] == key for key in table)

    def accept(self, table: dict):
        """The value of the longest phrase of ``table`` at the cursor (and move past it), else None."""
        best = max((key for key in table if self.words[self.pos : self.pos + len(key)] == key), key=len, default=None)
        if best is None:
            return None
        self.pos += len(best)
        return table[best]

    def expect(self, table: dict, expected: str):
        value = self.accept(table)
        if value is None:
            self.fail(f"expected {expected}")
        return value

    def fail(self, problem: str, at: int | None = None):
        at = self.pos if at is None else at
        where = repr(self.text[self.starts[at] :]) if at < len(self.words) else "the end"
        raise ParseError(f"cannot parse {self.what}: {problem} at {where}")

    def block(self, articles: dict | None) -> tuple[str, str]:
        """(colour, shape) of "a red star" / "the red star" (or "red star" when ``articles`` is None)."""
        if articles is not None:
            self.expect(articles, " or ".join(repr(" ".join(k)) for k in articles))
        color = self.expect(_COLORS, f"a colour ({', '.join(COLORS)})")
        shape = self.expect(_SHAPES, f"a shape ({', '.join(' '.join(k) for k in _SHAPES)})")
        return color, shape

    def end(self) -> None:
        if self.pos < len(self.words):
            self.fail("unexpected words")


def _read_caption(text: str) -> tuple[list[tuple[str, str, str]], list[tuple[tuple[str, str], str, tuple[str, str]]]]:
    reader = _Reader(text, "caption")
    reader.expect(_table([("an image of", True)]), "'An image of'")
    count_at = reader.pos
    count = reader.accept(_COUNTS)
    places: dict[tuple[str, str], str] = {}
    relations = []

    def located() -> tuple[str, str]:
        at = reader.pos
        block = reader.block(_ARTICLES)
        reader.expect(_REGION_INTROS, "a region ('in the', 'at the' or ',' and a cell)")
        cell = reader.expect(_PLACES, "a cell (top left ... bottom right)")
        if block in places:
            reader.fail(f"the {' '.join(block)} is described twice", at)
        places[block] = cell
        return block

    while True:
        first = located()
        rel_at = reader.pos
        rel = reader.accept(_RELATIONS)
        if rel is not None:
            second = located()
            (r1, c1), (r2, c2) = ROW_COLUMN[places[first]], ROW_COLUMN[places[second]]
            contradicted = {"left of": c1 > c2, "right of": c1 < c2, "above": r1 > r2, "below": r1 < r2}[rel]
            if contradicted:
                reader.fail(f"the relation '{rel}' contradicts the cells", rel_at)
            relations.append((first, rel, second))
        if reader.accept(_table([(".", True)])):
            break
        reader.expect(_SEPARATORS, "',', 'and' or '.'")
    reader.end()
    if count is not None and count != len(places):
        reader.fail(f"the count says {count} but {len(places)} blocks are described", count_at)
    return sorted((c, s, cell) for (c, s), cell in places.items()), relations


def parse(caption: str) -> list[tuple[str, str, str]]:
    """The scene summary a caption states: sorted (colour, shape, cell) triples, as
    ``Scene.summary()``. Accepts every caption ``caption()`` writes, in any case and spacing (and a
    little more: any mix of region styles, "a"/"an" either way, ", and" as a separator).

    Relations are checked, not used: the cells already fix the summary, and a relation the cells
    contradict ("a red star in the top right, left of a blue moon in the top left") raises
    ``ParseError``; one they cannot decide (same column) is accepted. A block described twice, or a
    count ("three blocks:") that disagrees with the blocks described, raises too."""
    return _read_caption(caption)[0]


def read(text: str) -> list[tuple[str, str, str]] | None:
    """The (colour, shape, cell) summary a caption states, or None if it does not parse."""
    try:
        return parse(text)
    except ParseError:
        return None


def parse_relations(caption: str) -> list[tuple[tuple[str, str], str, tuple[str, str]]]:
    """The relations a caption states, as ((colour, shape), relation, (colour, shape)) in order."""
    return _read_caption(caption)[1]


def parse_instruction(text: str) -> Goal:
    """The goal of an instruction: ``parse_instruction(instruction(...).text) == instruction(...).goal``
    for every family and template. Case and whitespace tolerant; raises ``ParseError`` naming the
    part it could not read. Any verb may start any family's sentence except "separate", which
    takes "the A from the B" only."""
    reader = _Reader(text, "instruction")
    the = _table([("the", "the")])
    verb = reader.expect(_VERBS, "a verb (push, move, slide, put, pull, separate)")
    a = reader.block(the)
    if verb == "separate":
        reader.expect(_table([("from", True)]), "'from'")
        goal = Goal("separate_blocks", (a, reader.block(the)))
    else:
        tail_at = reader.pos
        kind, value = reader.expect(
            _TAILS, "a target ('to the ...'), a direction ('left', 'up', ...), a side ('above the ...') or 'away from'"
        )
        if kind == "dir":
            goal = Goal("block2relativelocation", (a,), value)
        elif kind == "side":
            goal = Goal("block2block_relative_location", (a, reader.block(the)), value)
        elif kind == "from":
            goal = Goal("separate_blocks", (a, reader.block(the)))
        elif kind == "and":
            goal = Goal("separate_blocks", (a, reader.block(the)))
            reader.expect(_table([("apart", True)]), "'apart'")
        else:
            reader.expect(the, "'the'")
            if reader.peek(_COLORS):
                if value not in _TO_BLOCK:
                    reader.fail(f"'{value}' does not take a block", tail_at)
                goal = Goal("block2block", (a, reader.block(None)))
            else:
                if value not in _TO_PLACE:
                    reader.fail(f"'{value}' does not take a location", tail_at)
                goal = Goal("block2absolutelocation", (a,), reader.expect(_PLACES, "a block or a location"))
    reader.end()
    return goal


# ---- corpus ------------------------------------------------------------------------------------
def vocabulary() -> list[str]:
    """Every word and punctuation mark the grammar can write, lower case, sorted."""
    phrases = [
        "an image of : , .",
        *COLORS,
        "a an the",
        *(w for words in SHAPE_WORDS.values() for w in words),
        *(w for words in CELL_WORDS.values() for w in words),
        *NUMBER_WORDS,
        *(w for words in RELATION_WORDS.values() for w in words),
        *(w for words in DIRECTION_WORDS.values() for w in words),
        *(w for words in SIDE_WORDS.values() for w in words),
        *(t for ts in INSTRUCTION_TEMPLATES.values() for t in ts),
        "in the at the block blocks corner",
    ]
    return sorted({w for p in phrases for w in _tokens(re.sub(r"\{\w+\}", " ", p.lower()))})


def corpus(n: int, seed: int, max_blocks: int = 4, split: str = "train", traits: float = 0.0) -> list[str]:
    """``n`` texts for the language model, from the grammar alone: text ``i`` describes scene ``i``
    of ``split`` (``split_scene(split, seed, i, max_blocks)``: ``text``, the LM's own split, holds
    every colour x shape combination, ``val`` and ``test`` give held-out texts), a caption for
    even ``i`` (its blocks' shape and colour traits said with probability ``traits``, see :func:`caption`)
    and an instruction of a family drawn among those the scene allows for odd ``i``. The wording
    is drawn from its own stream ``default_rng([seed, SPLIT_IDS[split], i, 1])``, so the texts
    are reproducible and do not change the scenes."""
    texts = []
    for i in range(n):
        scene = split_scene(split, seed, i, max_blocks)
        rng = np.random.default_rng([seed, SPLIT_IDS[split], i, 1])
        if i % 2 == 0:
            texts.append(caption(scene, rng, traits=traits))
        else:
            families = [f for f in FAMILIES if len(scene.blocks) >= (2 if f in _PAIR_FAMILIES else 1)]
            texts.append(instruction(families[int(rng.integers(len(families)))], scene, rng).text)
    return texts
