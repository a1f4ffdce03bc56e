"""How the package installs: dependency caps, the constraints file, what a wheel carries, and a
``--help`` that loads no heavy library (README, "Quickstart")."""

import re
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest
from packaging.requirements import Requirement

import gats_mm
from gats_mm import paths

tomllib = pytest.importorskip("tomllib")  # Python 3.11 on
ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def requirements() -> list[Requirement]:
    project = PYPROJECT["project"]
    texts = [*project["dependencies"], *(r for extra in project["optional-dependencies"].values() for r in extra)]
    return [Requirement(text) for text in texts]


def pins() -> dict[str, str]:
    lines = (ROOT / "constraints.txt").read_text().splitlines()
    found = dict(line.split("==") for line in lines if line and not line.startswith("#"))
    return {name.lower().replace("_", "-"): pinned for name, pinned in found.items()}


def test_every_dependency_is_capped_below_an_untested_major_release():
    for requirement in requirements():
        operators = {spec.operator for spec in requirement.specifier}
        assert operators & {"<", "=="}, f"{requirement} has no upper bound"


def test_the_constraints_pin_every_dependency_within_its_range():
    pinned = pins()
    for requirement in requirements():
        name = requirement.name.lower().replace("_", "-")
        assert name in pinned, f"constraints.txt does not pin {name} (bash .ci/lock)"
        assert requirement.specifier.contains(pinned[name], prereleases=True), (requirement, pinned[name])


def test_the_wheel_lists_every_package_of_the_tree():
    """The packages are listed in pyproject.toml (for the shipped folders' mapping), not found."""
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    tree = {".".join(init.parent.relative_to(ROOT).parts) for init in (ROOT / "gats_mm").rglob("__init__.py")}
    assert tree <= listed, tree - listed
    mapped = PYPROJECT["tool"]["setuptools"]["package-dir"]
    assert mapped == {"gats_mm.checkpoints": "checkpoints", "gats_mm.tokenizers": "tokenizers"}


def test_shipped_folders_are_found_in_a_checkout():
    assert paths.CHECKPOINTS == ROOT / "checkpoints" and paths.TOKENIZERS == ROOT / "tokenizers"
    assert (paths.DEFAULT_BIMODAL / "config.json").is_file() and paths.DEFAULT_TEXT_TOKENIZER.is_file()


def test_version_is_the_installed_distribution_s():
    result = subprocess.run([sys.executable, "-m", "gats_mm.cli", "--version"], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout == f"gats-mm {gats_mm.__version__}\n"
    assert version("gats-mm") == gats_mm.__version__


def test_help_imports_no_heavy_library():
    probe = (
        "import contextlib, io, sys\n"
        "from gats_mm.cli import main\n"
        "for argv in (['--help'], ['train', '--help'], ['eval', '--help'], ['agent', '--help'], ['demo', '--help']):\n"
        "    with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
        "        main(argv)\n"
        "print(sorted(m for m in ('torch', 'gradio', 'mujoco', 'numpy') if m in sys.modules))"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def test_the_shipped_tokenizer_loads_without_the_training_half_of_tokenizers():
    """tokenizers 1.0 has no ``trainers``: loading must never import it, only training does."""
    probe = (
        "import sys\n"
        "sys.modules['tokenizers.trainers'] = None  # any import of it now fails\n"
        "from gats_mm.models.text import decode, encode, load_tokenizer\n"
        "tokenizer = load_tokenizer()\n"
        "print(decode(tokenizer, encode(tokenizer, 'An image of a red star.')))"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "an image of a red star."


def test_the_package_imports_its_core_names_lazily():
    result = subprocess.run(
        [sys.executable, "-c", "import sys, gats_mm; print('torch' in sys.modules, gats_mm.GATS.__module__)"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert result.stdout.split() == ["False", "gats_mm.core.gats"]
    assert set(gats_mm.__all__) == set(gats_mm._EXPORTS) and all(hasattr(gats_mm, name) for name in gats_mm.__all__)
    assert re.fullmatch(r"\d+\.\d+\.\d+", gats_mm.__version__)
