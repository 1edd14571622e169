"""Finding and streaming scenes: one entry point over every source format. Each format module offers
``is_source(path) -> bool`` and ``read_source(path) -> Iterator[Scene]`` (lazily);
:func:`iter_scenes` walks files, folders and globs in sorted order and yields scene by scene, in
bounded memory."""

from __future__ import annotations

import glob
import importlib
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import ModuleType

from navsds.datasets.types import Scene

#: Format name -> module implementing it. Order matters for ``auto``: the first match wins.
FORMAT_MODULES: dict[str, str] = {
    "womd": "navsds.datasets.womd",
    "womd-json": "navsds.datasets.womd_json",
    "av2": "navsds.datasets.argoverse2",
    "scenarionet": "navsds.datasets.scenarionet",
    "ethucy": "navsds.datasets.ethucy",
}

#: Every ``format`` name (the CLI's ``--format`` choices): ``auto`` and the keys of :data:`FORMAT_MODULES`.
FORMATS = ("auto", *FORMAT_MODULES)


def format_module(name: str) -> ModuleType:
    """The module implementing format ``name``."""
    try:
        return importlib.import_module(FORMAT_MODULES[name])
    except KeyError:
        raise ValueError(f"unknown format {name!r}; choose one of {', '.join(FORMATS)}") from None


def detect_format(path: Path) -> str | None:
    """The name of the format ``path`` is a source of, or None."""
    for name in FORMAT_MODULES:
        if format_module(name).is_source(path):
            return name
    return None


def _expand(path: str | os.PathLike[str]) -> list[Path]:
    text = os.fspath(path)
    if any(ch in text for ch in "*?["):
        hits = sorted(glob.glob(text, recursive=True))
        if not hits:
            raise FileNotFoundError(f"no file matches {text!r}")
        return [Path(h) for h in hits]
    p = Path(text)
    if not p.exists():
        raise FileNotFoundError(f"no such file or directory: {text!r}")
    return [p]


def iter_sources(
    paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]], format: str = "auto"
) -> Iterator[tuple[str, Path]]:
    """(format, path) for every source under ``paths`` (files, folders or globs), sorted, lazily.

    A folder that is itself a source (an AV2 log) is not descended into; files that no format
    claims are passed over (README, SOURCE.md, index pickles), since a dataset folder holds them.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    if format != "auto":
        format_module(format)  # fail early on a bad name
    for given in paths:
        for root in _expand(given):
            yield from _walk(root, format)


def _claims(path: Path, format: str) -> str | None:
    if format == "auto":
        return detect_format(path)
    return format if format_module(format).is_source(path) else None


def _walk(path: Path, format: str) -> Iterator[tuple[str, Path]]:
    found = _claims(path, format)
    if found is not None:
        yield found, path
        return
    if path.is_dir():
        for child in sorted(path.iterdir()):
            yield from _walk(child, format)


def iter_scenes(
    paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]], format: str = "auto"
) -> Iterator[Scene]:
    """Every scene under ``paths``, one at a time (see :func:`iter_sources`)."""
    for name, source in iter_sources(paths, format):
        yield from format_module(name).read_source(source)


def load_scenes(
    paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]], format: str = "auto"
) -> list[Scene]:
    """All scenes under ``paths`` in a list; raises if there are none."""
    scenes = list(iter_scenes(paths, format))
    if not scenes:
        raise FileNotFoundError(f"no {format if format != 'auto' else ''} scenes found under {paths!r}")
    return scenes
