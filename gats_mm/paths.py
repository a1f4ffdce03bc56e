"""Where the shipped models live, named once: ``checkpoints/tiny/`` and ``tokenizers/``.

In a checkout (and an editable install) they are the repository's top-level folders; a wheel
carries the same folders inside the package (``gats_mm/checkpoints``, ``gats_mm/tokenizers``, see
``pyproject.toml``). Importing this module imports nothing else, so the CLI's parsers can use it.
"""

from pathlib import Path

PACKAGE = Path(__file__).resolve().parent


def _shipped(name: str) -> Path:
    """The shipped folder ``name``: inside the installed package, else beside it in a checkout."""
    inside = PACKAGE / name
    return inside if inside.is_dir() else PACKAGE.parent / name


CHECKPOINTS = _shipped("checkpoints")
TOKENIZERS = _shipped("tokenizers")
DEFAULT_VQ = TOKENIZERS / "vq"
DEFAULT_TEXT_TOKENIZER = TOKENIZERS / "text" / "tokenizer.json"
DEFAULT_LM = CHECKPOINTS / "tiny" / "lm"
DEFAULT_VIT = CHECKPOINTS / "tiny" / "vit"
DEFAULT_BIMODAL = CHECKPOINTS / "tiny" / "bimodal"
DEFAULT_AGENT = CHECKPOINTS / "tiny" / "agent"
# The tokenizer before its codes were merged (the same weights): the shipped agent's demonstrations
# were encoded by it, so the agent is evaluated on the codes it learnt from.
AGENT_VQ = CHECKPOINTS / "tiny" / "previous" / "vq"
