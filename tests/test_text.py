import re

import numpy as np
import pytest

from gats_mm.models import text
from gats_mm.paths import DEFAULT_TEXT_TOKENIZER
from gats_mm.world import language
from gats_mm.world.description import MAX_BLOCKS, sample_scene
from gats_mm.world.splits import ALL_COMBOS


@pytest.fixture(scope="module")
def shipped():
    return text.load_tokenizer()


@pytest.fixture(scope="module")
def sentences():
    """Captions of every template for 1..8 blocks and instructions of every family and template."""
    rng = np.random.default_rng(0)
    out = []
    for n in range(1, MAX_BLOCKS + 1):
        scene = sample_scene(rng, n, ALL_COMBOS)
        out += [language.caption(scene, rng, t) for t in language.TEMPLATES]
        for family in language.FAMILIES:
            if n >= 2 or family in ("block2absolutelocation", "block2relativelocation"):
                count = len(language.INSTRUCTION_TEMPLATES[family])
                out += [language.instruction(family, scene, rng, template=i).text for i in range(count)]
    return out


def test_special_token_ids(shipped):
    small = text.train_tokenizer(language.corpus(100, seed=0))
    for tokenizer in (shipped, small):
        assert [tokenizer.token_to_id(t) for t in text.SPECIAL_TOKENS] == [0, 1, 2, 3, 4]
    assert (text.PAD_ID, text.BOS_ID, text.EOS_ID, text.MASK_ID) == (0, 1, 2, 3)


def test_shipped_tokenizer_round_trips_every_template(shipped, sentences):
    for sentence in sentences:
        ids = text.encode(shipped, sentence)
        assert ids[0] == text.BOS_ID and ids[-1] == text.EOS_ID
        assert text.UNK_ID not in ids
        assert text.decode(shipped, ids) == text.normalise(sentence) == " ".join(sentence.lower().split())
        assert text.encode(shipped, sentence, add_special=False) == ids[1:-1]


def test_every_grammar_word_is_one_token(shipped, sentences):
    for word in language.vocabulary():  # a mark follows a word: "star," is "▁star" + ","
        alone = word if word.isalpha() else f"a{word}"
        assert len(text.encode(shipped, alone, add_special=False)) == (1 if word.isalpha() else 2), word
    for sentence in sentences:  # so a sentence is as many tokens as words and punctuation marks
        assert len(text.encode(shipped, sentence, add_special=False)) == len(re.findall(r"\w+|[^\s\w]", sentence))


def test_trained_tokenizer_round_trips_and_normalises():
    texts = language.corpus(400, seed=1)
    tokenizer = text.train_tokenizer(texts, vocab_size=512)
    assert tokenizer.get_vocab_size() <= 512
    for sentence in texts[:50]:
        assert text.decode(tokenizer, text.encode(tokenizer, sentence)) == text.normalise(sentence)
    messy = "  An IMAGE of a Red   cube ,  top LEFT . "
    assert text.decode(tokenizer, text.encode(tokenizer, messy)) == "an image of a red cube , top left ."


def test_unseen_words_spell_out_instead_of_unk(shipped):
    ids = text.encode(shipped, "An image of a pink hexagon, 3 times.")
    assert text.UNK_ID not in ids
    assert text.decode(shipped, ids) == "an image of a pink hexagon, 3 times."
    assert text.UNK_ID in text.encode(shipped, "a red ★")


def test_default_path_is_the_repos_data_folder():
    root = DEFAULT_TEXT_TOKENIZER.parents[2]
    assert root / "tokenizers" / "text" / "tokenizer.json" == DEFAULT_TEXT_TOKENIZER
    assert (root / "gats_mm" / "models" / "text.py").is_file()
    assert not (root / "tokenizers" / "__init__.py").exists()  # a data folder, not a package


def test_load_tokenizer_errors_name_the_path(tmp_path):
    missing = tmp_path / "nowhere" / "tokenizer.json"
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
        text.load_tokenizer(missing)
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(ValueError, match=re.escape(str(broken))):
        text.load_tokenizer(broken)


def test_load_tokenizer_rejects_other_special_tokens(tmp_path):
    from tokenizers import Tokenizer, models

    other = tmp_path / "other.json"
    Tokenizer(models.WordLevel({"[UNK]": 0, "hello": 1}, unk_token="[UNK]")).save(str(other))
    with pytest.raises(ValueError, match=r"ids 0\.\.4"):
        text.load_tokenizer(other)


def test_build_is_deterministic(tmp_path):
    a = text.build_default_tokenizer(tmp_path / "a" / "tokenizer.json", n=300, seed=0)
    b = text.build_default_tokenizer(tmp_path / "b" / "tokenizer.json", n=300, seed=0)
    assert a.read_bytes() == b.read_bytes()
    assert text.load_tokenizer(a).get_vocab() == text.load_tokenizer(b).get_vocab()


def test_build_default_reproduces_the_shipped_file(tmp_path):
    rebuilt = text.build_default_tokenizer(tmp_path / "tokenizer.json")
    assert rebuilt.read_bytes() == DEFAULT_TEXT_TOKENIZER.read_bytes()
