"""The text tokenizer: a small BPE model trained with HuggingFace ``tokenizers`` on the world's corpus.

Why BPE over a closed word list: the grammar has only ~70 words, and BPE merges each of them into
one token (short sequences for the LM, as a word-level model would give), yet a word it never saw
("pink", "3") still encodes as letters instead of collapsing to ``[UNK]``. Only a character
outside printable ASCII becomes ``[UNK]``.

Normalisation: lower case, whitespace runs collapsed to one space, ends stripped (``normalise``).
Pre-tokenization: ``Metaspace`` marks each word's leading space (so spaces decode back exactly),
then punctuation is split off, so "star," is "▁star" + ",". Hence
``decode(tok, encode(tok, text)) == normalise(text)`` for every caption and instruction.

Special tokens have fixed ids: ``[PAD]`` 0, ``[BOS]`` 1, ``[EOS]`` 2, ``[MASK]`` 3, ``[UNK]`` 4.
"""

from __future__ import annotations

import string
from collections.abc import Iterable, Sequence
from pathlib import Path

import torch
from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, processors

from gats_mm.paths import DEFAULT_TEXT_TOKENIZER
from gats_mm.world import language

SPECIAL_TOKENS = ("[PAD]", "[BOS]", "[EOS]", "[MASK]", "[UNK]")
PAD_ID, BOS_ID, EOS_ID, MASK_ID, UNK_ID = range(len(SPECIAL_TOKENS))
# Texts in the shipped tokenizer's corpus. The vocabulary is closed (the grammar's word list is
# added anyway), so the corpus only orders the merges; 5k texts see every word hundreds of times
# and keep the rebuild fast enough for the test that checks it reproduces the shipped file.
DEFAULT_CORPUS_SIZE = 5_000
_ALPHABET = sorted(set(string.ascii_lowercase + string.digits + string.punctuation))


def normalise(text: str) -> str:
    """What the tokenizer keeps of a text: lower case, single spaces, no leading/trailing space."""
    return " ".join(text.split()).lower()


def train_tokenizer(texts: Iterable[str], vocab_size: int = 512) -> Tokenizer:
    """A BPE tokenizer trained on ``texts``. Training stops early, below ``vocab_size``, once every
    word of the texts is a single token (merges never cross a word boundary). Deterministic: the
    same texts give the same tokenizer."""
    # Imported here: loading the shipped tokenizer must not depend on the training half of the
    # library, which tokenizers 1.0 no longer has.
    from tokenizers import trainers

    tokenizer = Tokenizer(models.BPE(unk_token="[UNK]"))
    # Same normalisation as ``normalise``; Metaspace then splits on the single spaces.
    tokenizer.normalizer = normalizers.Sequence(
        [normalizers.Replace(Regex(r"\s+"), " "), normalizers.Strip(), normalizers.Lowercase()]
    )
    tokenizer.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.Metaspace(prepend_scheme="always"), pre_tokenizers.Punctuation("isolated")]
    )
    tokenizer.decoder = decoders.Metaspace(prepend_scheme="always")
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(SPECIAL_TOKENS),  # ids in this order: 0..4
        initial_alphabet=_ALPHABET,  # letters the corpus lacks still encode
        show_progress=False,
    )
    tokenizer.train_from_iterator(texts, trainer=trainer)
    tokenizer.post_processor = processors.TemplateProcessing(
        single="[BOS] $A [EOS]", special_tokens=[("[BOS]", BOS_ID), ("[EOS]", EOS_ID)]
    )
    return tokenizer


def load_tokenizer(path: str | Path | None = None) -> Tokenizer:
    """The tokenizer saved at ``path`` (default: the shipped ``tokenizers/text/tokenizer.json``)."""
    path = Path(DEFAULT_TEXT_TOKENIZER if path is None else path)
    if not path.is_file():
        raise FileNotFoundError(f"no text tokenizer at {path} (build it with `gats-mm train tokenizer`)")
    try:
        tokenizer = Tokenizer.from_file(str(path))
    except Exception as error:  # the library raises a bare Exception carrying a serde message
        raise ValueError(f"{path} is not a valid tokenizer file: {error}") from None
    ids = [tokenizer.token_to_id(t) for t in SPECIAL_TOKENS]
    if ids != list(range(len(SPECIAL_TOKENS))):
        raise ValueError(f"{path}: special tokens {SPECIAL_TOKENS} must have ids 0..4, found {ids}")
    return tokenizer


def encode(tokenizer: Tokenizer, text: str, add_special: bool = True) -> list[int]:
    """Token ids of ``text``, framed by ``[BOS]`` ... ``[EOS]`` when ``add_special``."""
    return tokenizer.encode(text, add_special_tokens=add_special).ids


def tokenize(texts: Sequence[str], tokenizer: Tokenizer | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch of texts -> ids [N, L] ([BOS] text [EOS], right-padded with [PAD]) and mask [N, L]
    (True for real tokens), with ``tokenizer`` (default: the shipped one)."""
    tokenizer = tokenizer or load_tokenizer()
    rows = [encode(tokenizer, text) for text in texts]
    ids = torch.full((len(rows), max(map(len, rows), default=0)), PAD_ID, dtype=torch.long)
    for i, row in enumerate(rows):
        ids[i, : len(row)] = torch.tensor(row)
    return ids, ids != PAD_ID


def decode(tokenizer: Tokenizer, ids: Iterable[int]) -> str:
    """The text of ``ids``, special tokens dropped: ``normalise`` of what was encoded."""
    return tokenizer.decode(list(ids), skip_special_tokens=True)


def build_default_tokenizer(
    out: str | Path = DEFAULT_TEXT_TOKENIZER, n: int = DEFAULT_CORPUS_SIZE, seed: int = 0
) -> Path:
    """The recipe of the shipped tokenizer: train on ``language.corpus(n, seed)`` plus the grammar's
    full word list (so words the 1..4-block corpus never writes, such as "eight", are single
    tokens too) and save it at ``out``. Building twice writes the identical file."""
    tokenizer = train_tokenizer([*language.corpus(n, seed), " ".join(language.vocabulary())])
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tokenizer.save(str(out))
    return out
