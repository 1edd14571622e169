"""Dependencies point one way: numerics <- datasets, models <- inference <- evaluation <- experiments
<- the CLI (``../shared/ARCHITECTURE.md``, "Dependency direction").

Every import of every module is read from its source (module level, inside functions and under
``TYPE_CHECKING`` alike: a type-only arrow is still an arrow), so a wrong-way import anywhere fails
here with the module, the line and the rule it breaks.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: Source folder -> the package it installs as (pyproject's package-dir).
PACKAGES = {
    "navsds": "navsds",
    "models": "navsds.models",
    "inference": "navsds.inference",
    "evaluation": "navsds.evaluation",
    "datasets": "navsds.datasets",
}

#: Layer -> the navsds modules (prefixes) it may import. The first matching layer of a module is its own.
ALLOWED = {
    "navsds.numerics": ("navsds.numerics",),
    "navsds.datasets": ("navsds.datasets", "navsds.numerics"),
    # a model takes arrays and the data types' fields, never a loader, a selection or a transform
    "navsds.models": ("navsds.models", "navsds.numerics", "navsds.datasets.types", "navsds.datasets.errors"),
    "navsds.inference": ("navsds.inference", "navsds.models", "navsds.numerics", "navsds.datasets.types",
                         "navsds.datasets.errors"),
    "navsds.evaluation.experiments": ("navsds.evaluation", "navsds.inference", "navsds.models", "navsds.numerics",
                                      "navsds.datasets"),
    # evaluation's library modules never import an experiment runner
    "navsds.evaluation": ("navsds.evaluation.", "navsds.inference", "navsds.models", "navsds.numerics",
                          "navsds.datasets"),
    "navsds.cli": ("navsds",),
    "navsds.__main__": ("navsds.cli",),
    "navsds": ("navsds.numerics",),  # the root package's own modules (version): nothing above them
}
FORBIDDEN_INSIDE = {"navsds.evaluation": ("navsds.evaluation.experiments",)}


def module_files() -> dict[str, Path]:
    """Dotted module name -> source file, for every module of the distribution."""
    out = {}
    for folder, package in PACKAGES.items():
        for path in sorted((REPO / folder).rglob("*.py")):
            rel = path.relative_to(REPO / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([package, *parts])] = path
    return out


def navsds_imports(name: str, path: Path) -> list[tuple[int, str]]:
    """(line, imported module) for every import of a navsds module in ``path`` (relative ones resolved)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")
                base = base if is_package else base[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module
            # `from navsds.inference import flat_random` imports a module: name it
            found += [(node.lineno, f"{target}.{alias.name}") for alias in node.names]
    return [(line, mod) for line, mod in found if mod == "navsds" or mod.startswith("navsds.")]


def layer_of(name: str) -> str:
    for layer in ALLOWED:
        if name == layer or name.startswith(layer + "."):
            return layer
    raise AssertionError(f"{name}: in no layer")


def allows(prefix: str, target: str) -> bool:
    if prefix.endswith("."):
        return target.startswith(prefix)
    return target == prefix or target.startswith(prefix + ".")


MODULES = module_files()


def test_every_module_is_in_a_layer():
    for name in MODULES:
        layer_of(name)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_imports_point_down_the_layers(name):
    layer = layer_of(name)
    wrong = []
    for line, target in navsds_imports(name, MODULES[name]):
        ok = any(allows(p, target) for p in ALLOWED[layer])
        ok = ok and not any(allows(p, target) for p in FORBIDDEN_INSIDE.get(layer, ()))
        if not ok:
            wrong.append(f"{MODULES[name].relative_to(REPO)}:{line} imports {target}")
    assert not wrong, f"{name} ({layer}) may import only {ALLOWED[layer]}:\n" + "\n".join(wrong)


def test_the_checker_sees_a_wrong_way_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import numpy\n\ndef f():\n    from navsds.evaluation.predictors import SLDSFitted\n")
    assert navsds_imports("navsds.models.bad", bad) == [(4, "navsds.evaluation.predictors.SLDSFitted")]
    assert not any(allows(p, "navsds.evaluation.predictors") for p in ALLOWED["navsds.models"])
    rel = tmp_path / "pkg"
    rel.mkdir()
    (rel / "mod.py").write_text("from .experiments import table1\n")
    assert navsds_imports("navsds.evaluation.mod", rel / "mod.py") == [(1, "navsds.evaluation.experiments.table1")]


def test_module_names_are_unique_across_packages():
    """One ``occlusion`` module, one ``predictive`` module: a name says which module it is."""
    seen: dict[str, list[str]] = {}
    for name in MODULES:
        leaf = name.rsplit(".", 1)[-1]
        if MODULES[name].name != "__init__.py":
            seen.setdefault(leaf, []).append(name)
    repeated = {leaf: names for leaf, names in seen.items() if len(names) > 1}
    assert not repeated, f"module names used more than once: {repeated}"
