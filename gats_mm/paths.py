"""Where the shipped models live, named once: the repository's ``checkpoints/tiny/`` and
``tokenizers/``. Importing this module imports nothing else, so the CLI's parsers can use it."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_VQ = ROOT / "tokenizers" / "vq"
DEFAULT_TEXT_TOKENIZER = ROOT / "tokenizers" / "text" / "tokenizer.json"
DEFAULT_LM = ROOT / "checkpoints" / "tiny" / "lm"
DEFAULT_VIT = ROOT / "checkpoints" / "tiny" / "vit"
DEFAULT_BIMODAL = ROOT / "checkpoints" / "tiny" / "bimodal"
DEFAULT_AGENT = ROOT / "checkpoints" / "tiny" / "agent"
APP = ROOT / "app" / "demo.py"
