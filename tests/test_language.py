import re

import numpy as np
import pytest

from gats_mm.models.text import load_tokenizer
from gats_mm.world import language
from gats_mm.world.description import COLORS, MAX_BLOCKS, SHAPES, Block, Scene, sample_scene
from gats_mm.world.language import (
    CELL_WORDS,
    COLOUR_TRAITS,
    DIRECTION_STEPS,
    DIRECTION_WORDS,
    FAMILIES,
    INSTRUCTION_TEMPLATES,
    RELATION_WORDS,
    ROW_COLUMN,
    SHAPE_TRAITS,
    SHAPE_WORDS,
    SIDE_WORDS,
    TEMPLATES,
    ParseError,
    caption,
    corpus,
    instruction,
    parse,
    parse_instruction,
    parse_relations,
    relation,
)
from gats_mm.world.splits import ALL_COMBOS, HELDOUT_COMBOS

PAIR_FAMILIES = {"block2block", "block2block_relative_location", "separate_blocks"}


def scenes(n_blocks, count, seed=0):
    rng = np.random.default_rng([seed, n_blocks])
    return [sample_scene(rng, n_blocks, ALL_COMBOS) for _ in range(count)]


def template_of(text):
    """Which template wrote a caption of two or more blocks, read off its surface."""
    text = text.lower()
    structure = (
        "count"
        if re.search(r"blocks?:", text)
        else "relation"
        if re.search(r", (to the )?(left of|right of|above|below) ", text)
        else "list"
    )
    style = "in" if " in the " in text else "at" if " at the " in text else "comma"
    return f"{structure}/{style}"


def test_there_are_nine_templates():
    assert len(TEMPLATES) == 9 == len(set(TEMPLATES))


@pytest.mark.parametrize("template", TEMPLATES)
def test_every_template_round_trips_for_1_to_8_blocks(template):
    for n in range(1, MAX_BLOCKS + 1):
        for i, scene in enumerate(scenes(n, 6)):
            text = caption(scene, np.random.default_rng(i), template)
            assert text.startswith("An image of ") and text.endswith(".")
            assert parse(text) == scene.summary(), text
            if n >= 2:
                assert template_of(text) == template, text


def test_drawn_templates_cover_every_template_and_synonym():
    drawn, words = set(), set()
    for i, scene in enumerate(scenes(3, 300)):
        text = caption(scene, np.random.default_rng(i))
        assert parse(text) == scene.summary()
        drawn.add(template_of(text))
        words.add(text.lower())
    assert drawn == set(TEMPLATES)
    everything = " ".join(words)
    forms = [w for table in (SHAPE_WORDS, CELL_WORDS, RELATION_WORDS) for ws in table.values() for w in ws]
    assert [w for w in forms if f" {w}" not in everything] == []


def test_caption_of_four_blocks_is_short():
    longest = max(
        len(caption(scene, np.random.default_rng(i), t).split())
        for i, scene in enumerate(scenes(4, 30))
        for t in TEMPLATES
    )
    assert longest < 50


def test_relations_are_true_of_positions():
    for n in range(2, MAX_BLOCKS + 1):
        for i, scene in enumerate(scenes(n, 20)):
            text = caption(scene, np.random.default_rng(i), "relation/in")
            found = parse_relations(text)
            assert len(found) == n // 2
            by_name = {(b.color, b.shape): b for b in scene.blocks}
            for first, rel, second in found:
                a, b = by_name[first], by_name[second]
                holds = {"left of": a.x < b.x, "right of": a.x > b.x, "above": a.y > b.y, "below": a.y < b.y}
                assert holds[rel], (text, rel)
                assert rel == relation(a, b)


def test_relation_follows_the_dominant_axis():
    a, b = Block("red", "star", -0.5, 0.1), Block("blue", "moon", 0.5, 0.3)
    assert relation(a, b) == "left of" and relation(b, a) == "right of"
    c = Block("green", "cube", -0.4, -0.7)
    assert relation(c, a) == "below" and relation(a, c) == "above"


def test_parse_is_case_and_whitespace_tolerant():
    assert parse("  an IMAGE of A Red  Star ,TOP LEFT .") == [("red", "star", "top left")]
    assert parse(
        "AN IMAGE OF TWO BLOCKS: A BLUE SQUARE IN THE LOWER LEFT CORNER AND AN ORANGE DISC AT THE MIDDLE."
    ) == [
        ("blue", "cube", "bottom left"),
        ("orange", "circle", "center"),
    ]


@pytest.mark.parametrize(
    ("text", "part"),
    [
        ("An image of a red star in the top left corner, a pink moon.", "'pink moon.'"),
        ("A photo of a red star.", "'a photo of a red star.'"),
        ("An image of a red star in the top left corner", "at the end"),
        ("An image of a red star near the top left.", "'near the top left.'"),
        ("An image of a red star in the center corner.", "'corner.'"),
        ("An image of a red star in the top left corner. Nice.", "'nice.'"),
        ("An image of a red rhombus, top left.", "'rhombus, top left.'"),
    ],
)
def test_parse_errors_name_the_unparsed_part(text, part):
    with pytest.raises(ParseError, match=re.escape(part)):
        parse(text)


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("An image of three blocks: a red star, top left and a blue moon, center.", "the count says 3 but 2"),
        ("An image of a red star, top left and a red star, center.", "the red star is described twice"),
        ("An image of a red star in the top right, left of a blue moon in the top left.", "'left of' contradicts"),
        ("An image of a red star in the bottom center, above a blue moon in the top center.", "'above' contradicts"),
    ],
)
def test_parse_rejects_inconsistent_captions(text, problem):
    with pytest.raises(ParseError, match=problem):
        parse(text)


def test_parse_error_is_a_value_error():
    assert issubclass(ParseError, ValueError)


def test_caption_argument_errors():
    with pytest.raises(ValueError, match="1 to 8 blocks"):
        caption(Scene(()), np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown caption template"):
        caption(scenes(1, 1)[0], np.random.default_rng(0), "poem")


def check_goal(goal, scene):
    blocks = {(b.color, b.shape): b for b in scene.blocks}
    assert all(name in blocks for name in goal.blocks)
    assert len(set(goal.blocks)) == len(goal.blocks) == (2 if goal.family in PAIR_FAMILIES else 1)
    first = blocks[goal.blocks[0]]
    if goal.family == "block2absolutelocation":
        assert goal.target in ROW_COLUMN and goal.target != first.cell
    elif goal.family == "block2relativelocation":
        (row, column), (dr, dc) = ROW_COLUMN[first.cell], DIRECTION_STEPS[goal.target]
        assert 0 <= row + dr <= 2 and 0 <= column + dc <= 2
    elif goal.family == "block2block_relative_location":
        assert goal.target in SIDE_WORDS
    else:
        assert goal.target is None


@pytest.mark.parametrize("family", FAMILIES)
def test_every_instruction_template_round_trips(family):
    for index in range(len(INSTRUCTION_TEMPLATES[family])):
        for n in range(2 if family in PAIR_FAMILIES else 1, MAX_BLOCKS + 1):
            for i, scene in enumerate(scenes(n, 4, seed=index)):
                made = instruction(family, scene, np.random.default_rng(i), template=index)
                assert made.goal.family == family
                assert parse_instruction(made.text) == made.goal, made.text
                check_goal(made.goal, scene)


def test_drawn_instructions_use_every_template_and_phrase():
    texts = set()
    for family in FAMILIES:
        for i, scene in enumerate(scenes(4, 150)):
            made = instruction(family, scene, np.random.default_rng(i))
            assert parse_instruction(made.text) == made.goal
            texts.add(made.text)
    everything = "\n".join(texts)
    for templates in INSTRUCTION_TEMPLATES.values():
        for t in templates:
            pattern = re.escape(t).replace(r"\{a\}", ".+").replace(r"\{b\}", ".+")
            pattern = re.sub(r"\\\{\w+\\\}", ".+", pattern)
            assert re.search(f"^{pattern}$", everything, re.M), t
    forms = [w for table in (DIRECTION_WORDS, SIDE_WORDS) for ws in table.values() for w in ws]
    assert [w for w in forms if f" {w}" not in everything] == []


def test_side_targets_are_not_already_done():
    for i, scene in enumerate(scenes(3, 100)):
        goal = instruction("block2block_relative_location", scene, np.random.default_rng(i)).goal
        blocks = {(b.color, b.shape): b for b in scene.blocks}
        current = relation(blocks[goal.blocks[0]], blocks[goal.blocks[1]])
        assert {"left of": "left", "right of": "right", "above": "top", "below": "bottom"}[current] != goal.target


def test_separate_names_the_closest_pair():
    scene = Scene(
        (Block("red", "cube", -0.7, 0.7), Block("blue", "moon", -0.2, 0.7), Block("green", "star", 0.7, -0.7))
    )
    goal = instruction("separate_blocks", scene, np.random.default_rng(0)).goal
    assert set(goal.blocks) == {("red", "cube"), ("blue", "moon")}


def test_instruction_argument_errors():
    one = scenes(1, 1)[0]
    with pytest.raises(ValueError, match="needs 2 blocks"):
        instruction("separate_blocks", one, np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown task family"):
        instruction("stack", one, np.random.default_rng(0))


def test_parse_instruction_examples_and_tolerance():
    assert parse_instruction("PUSH the red star  to the Blue Moon") == language.Goal(
        "block2block", (("red", "star"), ("blue", "moon"))
    )
    assert parse_instruction("move the blue square to the lower right corner").target == "bottom right"
    assert parse_instruction("push the red star left").target == "left"
    assert parse_instruction("put the red star to the left of the blue moon").target == "left"
    assert parse_instruction("separate the red moon from the green cube").family == "separate_blocks"


@pytest.mark.parametrize(
    ("text", "part"),
    [
        ("push the red star leftwards", "'leftwards'"),
        ("separate the red star and the blue moon", "'and the blue moon'"),
        ("slide the red star into the blue moon", "'into the blue moon'"),
        ("push the red star next to the top left corner", "'next to the top left corner'"),
        ("push the red star to the left of the blue moon please", "'please'"),
        ("push the red star to the left of", "at the end"),
        ("shove the red star left", "'shove the red star left'"),
        ("push the pink star left", "'pink star left'"),
    ],
)
def test_parse_instruction_errors_name_the_unparsed_part(text, part):
    with pytest.raises(ParseError, match=re.escape(part)):
        parse_instruction(text)


def test_corpus_is_deterministic_and_mixes_captions_and_instructions():
    texts = corpus(200, seed=0)
    assert texts == corpus(200, seed=0) and texts != corpus(200, seed=1)
    assert all(t.startswith("An image of") for t in texts[::2])
    assert {parse_instruction(t).family for t in texts[1::2]} == set(FAMILIES)


def test_corpus_holds_no_heldout_combination():
    texts = corpus(2000, seed=0)
    named = set()
    for text in texts:
        if text.startswith("An image of"):
            named |= {(c, s) for c, s, _ in parse(text)}
        else:
            named |= set(parse_instruction(text).blocks)
    assert not named & HELDOUT_COMBOS
    assert len(named) == len(ALL_COMBOS) - len(HELDOUT_COMBOS)  # every training pair shows up
    everything = "\n".join(texts).lower()
    spoken = [f"{c} {w}" for c, s in HELDOUT_COMBOS for w in SHAPE_WORDS[s]]
    assert [p for p in spoken if re.search(rf"\b{p}\b", everything)] == []


def test_the_lm_corpus_names_every_combination_with_traits_in_some_captions():
    """The LM reads of all 36 combinations (paired image-text data holds no held-out one:
    test_splits, test_dataset); shape and colour traits follow shape words in a share of its captions."""
    texts = corpus(3000, seed=0, split="text", traits=0.5)
    named = set()
    for text in texts:
        plain = text
        for trait in [*SHAPE_TRAITS.values(), *COLOUR_TRAITS.values()]:
            plain = plain.replace(f" {trait}", "")
        if text.startswith("An image of"):
            named |= {(c, s) for c, s, _ in parse(plain)}
        else:
            named |= set(parse_instruction(text).blocks)
    assert named == set(ALL_COMBOS)
    captions = texts[::2]
    with_traits = [t for t in captions if any(trait in t for trait in SHAPE_TRAITS.values())]
    assert 0.4 < len(with_traits) / len(captions) < 0.95  # each block's trait is said half of the time
    for text in with_traits[:50]:
        with pytest.raises(ParseError):  # such a text is no caption
            parse(text)


def test_each_trait_starts_with_a_token_of_its_own():
    """What makes the LM's state at a colour or shape word tell them apart: the very next token."""
    tokenizer = load_tokenizer()
    for table in (SHAPE_TRAITS, COLOUR_TRAITS):
        first = {tokenizer.encode(f"a {trait}").tokens[2] for trait in table.values()}
        assert len(first) == len(table)
        assert not first & {tokenizer.encode(f"a {word}").tokens[2] for word in [*COLORS, *SHAPES]}


def test_traits_follow_their_word_and_leave_plain_captions_as_they_were():
    scene = Scene((Block("red", "star", -0.6, 0.6), Block("blue", "moon", 0.6, -0.6)))
    text = caption(scene, np.random.default_rng(0), "list/in", traits=1.0)
    assert "a red fire-coloured star ten-sided in the" in text
    assert "a blue sea-coloured moon two-horned in the" in text
    for seed in range(20):
        assert caption(scene, np.random.default_rng(seed), traits=0.0) == caption(scene, np.random.default_rng(seed))


def test_vocabulary_holds_every_word_written():
    vocabulary = set(language.vocabulary())
    texts = corpus(500, seed=3) + [
        caption(scene, np.random.default_rng(i), t) for i, scene in enumerate(scenes(8, 4)) for t in TEMPLATES
    ]
    written = {w for t in texts for w in re.findall(r"[a-z]+|[^\sa-z]", t.lower())}
    assert written <= vocabulary
