"""Sphinx configuration of the navsds documentation.

The build is offline (no intersphinx inventories, no downloaded theme) and runs with warnings as
errors in ``tests/test_docs.py``. navsds must be installed (``pip install -e .``): its subpackages
live in top-level folders that only the installed package maps to ``navsds.*``.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import os

from sphinx.ext import napoleon

import navsds  # the root package only: jax is first imported by autodoc, after the line below

# Importing the library for autodoc must not probe for accelerators or print their warnings.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

project = "navsds"
author = "the navsds authors"
copyright = "2024-2025, the navsds authors"
release = navsds.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
]

exclude_patterns = ["_build"]
html_theme = "alabaster"
html_static_path: list[str] = []

autodoc_member_order = "bysource"

napoleon_google_docstring = True
napoleon_numpy_docstring = False
# The types of the Attributes entries already show in the class signature; napoleon would repeat
# them as "Type:" fields, which the offline build cannot parse into references (dict[str, int]).
napoleon_attr_annotations = False

# Every cross-reference to a navsds object must resolve; only references into other libraries
# (whose inventories an offline build cannot fetch) are let through as plain text.
nitpicky = True
EXTERNAL = (
    "jax", "jnp", "np", "numpy", "numpyro", "dist", "optax", "shapely", "arviz", "az", "matplotlib",
    "plt", "pyarrow", "funsor", "tqdm", "google", "pathlib", "os", "collections", "typing", "types",
    "argparse", "logging", "dataclasses", "io", "enum",
)
nitpick_ignore_regex = [(r"py:.*", rf"~?({'|'.join(EXTERNAL)})(\..*)?")]


def _qualified_name(module_name: str, class_name: str | None, target: str) -> str | None:
    """The full dotted name of ``target`` as the module ``module_name`` (and class) sees it, e.g.
    ``Scene`` in ``navsds.datasets.womd`` -> ``navsds.datasets.types.Scene``; None if it is no name there."""
    try:
        obj = importlib.import_module(module_name)
    except ImportError:
        return None
    prefix = module_name
    parts = target.lstrip("~.").split(".")
    if class_name and not hasattr(obj, parts[0]) and hasattr(obj, class_name.split(".")[0]):
        parts = [*class_name.split("."), *parts]
    for part in parts:
        if not hasattr(obj, part):
            return None
        obj = getattr(obj, part)
        if inspect.ismodule(obj):
            prefix = obj.__name__
        elif (inspect.isclass(obj) or inspect.isfunction(obj)) and _defined_at(obj):
            prefix = f"{obj.__module__}.{obj.__qualname__}"
        else:
            prefix = f"{prefix}.{part}"
    return prefix


def _defined_at(obj) -> bool:
    """Whether ``obj`` is reachable under its own ``__module__`` and ``__qualname__`` (a class built
    at runtime, such as a protobuf message class, is known only by the name it is bound to)."""
    try:
        found = importlib.import_module(obj.__module__)
        for part in obj.__qualname__.split("."):
            found = getattr(found, part)
    except (ImportError, AttributeError, TypeError):
        return False
    return found is obj


def _resolve_imported_names(app, env, node, contnode):
    # Docstrings name things as their module imports them (``:class:`Scene``` in a loader that
    # imported Scene from navsds.datasets.types); Sphinx looks such a name up only in the module
    # being documented. Resolve it through the module's namespace; a name that leads nowhere in
    # navsds still warns.
    if node.get("refdomain") != "py" or not node.get("py:module"):
        return None
    full = _qualified_name(node["py:module"], node.get("py:class"), node["reftarget"])
    if full is None or full == node["reftarget"]:
        return None
    if not full.startswith("navsds."):
        return contnode if full.split(".")[0] in EXTERNAL else None
    domain = env.get_domain("py")
    return domain.resolve_xref(env, node["refdoc"], app.builder, node["reftype"], full, node, contnode)


def _napoleon_except_data(app, what, name, obj, options, lines):
    # ``#:`` comments on module constants are prose; napoleon would read a first line such as
    # "Seconds per step: 0.4 s" as "type: description" and turn the prose into a type reference.
    if what not in ("data", "attribute"):
        napoleon._process_docstring(app, what, name, obj, options, lines)


def _factory_defaults(app, what, name, obj, options, signature, return_annotation):
    # A dataclass field with a default_factory shows as "= <factory>", which is no Python
    # expression: Sphinx then cannot parse the signature and splits it at every comma
    # ("dict[str", "int]"). Show the factory call instead, e.g. "= RecurrentTransitions()" ("..." for a lambda).
    if what != "class" or not signature or "<factory>" not in signature or not dataclasses.is_dataclass(obj):
        return None
    for f in dataclasses.fields(obj):
        if f.init and f.default_factory is not dataclasses.MISSING:
            factory = getattr(f.default_factory, "__name__", "")
            signature = signature.replace("<factory>", f"{factory}()" if factory.isidentifier() else "...", 1)
    return signature, return_annotation


def _skip_namedtuple_aliases(app, what, name, obj, skip, options):
    # A NamedTuple's fields are documented once, by its docstring's Attributes section; autodoc
    # would list them a second time as the generated "Alias for field number N" properties.
    doc = getattr(obj, "__doc__", None) or ""
    if what == "class" and doc.startswith("Alias for field number"):
        return True
    return None


def setup(app):
    for listener in list(app.events.listeners["autodoc-process-docstring"]):
        if listener.handler is napoleon._process_docstring:
            app.disconnect(listener.id)
    app.connect("autodoc-process-docstring", _napoleon_except_data)
    app.connect("autodoc-skip-member", _skip_namedtuple_aliases)
    app.connect("autodoc-process-signature", _factory_defaults)
    app.connect("missing-reference", _resolve_imported_names)
