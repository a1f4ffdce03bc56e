"""The package's layers (the list in ``gats_mm/__init__.py``'s docstring) hold for every import.

Every module of ``gats_mm/`` is parsed with ``ast`` (nothing is imported), and each of its
imports, at the top or inside a function, ``if TYPE_CHECKING`` included, is mapped to the layer
it reaches: the subpackage or top-level module after ``gats_mm.``. ``from gats_mm import NAME``
reaches the module the package's lazy exports take ``NAME`` from (the core), or the submodule
``NAME``. A module may import its own layer and the layers of earlier lines of the list only.
"""

from __future__ import annotations

import ast
import re
from collections import defaultdict
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "gats_mm"
LINE = re.compile(r"^    ([a-z_]+(?:, [a-z_]+)*) {2,}\S")


def tiers() -> dict[str, int]:
    """Each layer's line in the docstring's list (0: the lowest)."""
    docstring = ast.get_docstring(ast.parse((PACKAGE / "__init__.py").read_text()))
    assert docstring and "Layers, lowest first." in docstring, "gats_mm/__init__.py's docstring lists no layers"
    listed = docstring.split("Layers, lowest first.", 1)[1]
    rows = [m.group(1).split(", ") for m in map(LINE.match, listed.splitlines()) if m]
    found = {layer: tier for tier, row in enumerate(rows) for layer in row}
    assert len(found) == sum(map(len, rows)), f"a layer is listed twice: {rows}"
    return found


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(path): path for path in sorted(PACKAGE.rglob("*.py"))}


def exports() -> dict[str, str]:
    """The package's lazy exports (``_EXPORTS`` of ``gats_mm/__init__.py``): name -> module."""
    tree = ast.parse((PACKAGE / "__init__.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "_EXPORTS" for t in node.targets):
            return ast.literal_eval(node.value)
    raise AssertionError("gats_mm/__init__.py has no _EXPORTS")


def imported(name: str, path: Path) -> list[tuple[int, str]]:
    """(line, module) of every module of gats_mm that the module ``name`` at ``path`` imports."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    known, lazy = modules(), exports()
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the module's package, one level up per extra dot
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            for alias in node.names:
                if base == "gats_mm" and alias.name in lazy:
                    found.append((node.lineno, lazy[alias.name]))
                elif f"{base}.{alias.name}" in known:
                    found.append((node.lineno, f"{base}.{alias.name}"))
                else:
                    found.append((node.lineno, base))
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", None)) in ("import_module", "__import__")
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            found.append((node.lineno, node.args[0].value))
    if name == "gats_mm":  # the lazy exports are imports too
        found += [(0, target) for target in lazy.values()]
    return [(line, target) for line, target in found if target == "gats_mm" or target.startswith("gats_mm.")]


def layer(module: str) -> str:
    """The layer of a module of gats_mm: the part after ``gats_mm.``; the package itself is core."""
    return module.split(".")[1] if "." in module else "core"


def imports_by_layer() -> list[tuple[str, str, int, str]]:
    """(importing layer, where, line, imported module) for every import within gats_mm."""
    rows = []
    for name, path in modules().items():
        where = str(path.relative_to(PACKAGE.parent))
        rows += [(layer(name), where, line, target) for line, target in imported(name, path)]
    return rows


def test_every_module_belongs_to_a_listed_layer():
    listed = tiers()
    unlisted = sorted({layer(name) for name in modules()} - set(listed))
    assert not unlisted, f"{unlisted}: not in the layers of gats_mm/__init__.py's docstring; add them there"
    stale = sorted(set(listed) - {layer(name) for name in modules()})
    assert not stale, f"{stale}: listed as layers in gats_mm/__init__.py but no such subpackage or module"


def test_the_lazy_exports_are_the_core_s_names():
    assert {layer(module) for module in exports().values()} == {"core"}
    assert all(module in modules() for module in exports().values())


def test_no_module_imports_a_layer_above_its_own_or_beside_it():
    tier = tiers()
    wrong = [
        f"{where}:{line} imports {target}: layer {layer(target)} is "
        f"{'above' if tier[layer(target)] > tier[source] else 'beside'} {source}"
        for source, where, line, target in imports_by_layer()
        if layer(target) != source and tier.get(layer(target), -1) >= tier[source]
    ]
    assert not wrong, "imports against the layers of gats_mm/__init__.py:\n" + "\n".join(wrong)


def test_the_core_imports_nothing_else_of_the_package():
    outside = [f"{w}:{n} imports {t}" for s, w, n, t in imports_by_layer() if s == "core" and layer(t) != "core"]
    assert not outside, "\n".join(outside)


def test_the_layers_import_one_another_without_a_cycle():
    edges = defaultdict(set)
    for source, _, _, target in imports_by_layer():
        if layer(target) != source:
            edges[source].add(layer(target))
    state: dict[str, str] = {}

    def visit(node: str, path: list[str]) -> None:
        if state.get(node) == "done":
            return
        if state.get(node) == "open":
            raise AssertionError("import cycle between layers: " + " -> ".join([*path[path.index(node) :], node]))
        state[node] = "open"
        for after in sorted(edges[node]):
            visit(after, [*path, node])
        state[node] = "done"

    for node in sorted(edges):
        visit(node, [])


def test_the_check_sees_an_upward_import_inside_a_function(tmp_path):
    """A lazy import of a higher layer (here the core reaching for a model) is caught."""
    module = tmp_path / "gats_mm" / "core" / "upward.py"
    module.parent.mkdir(parents=True)
    module.write_text("def f():\n    from gats_mm.models.vit import ViT\n\n    return ViT\n")
    assert imported("gats_mm.core.upward", module) == [(2, "gats_mm.models.vit")]
    assert tiers()["models"] > tiers()["core"]
