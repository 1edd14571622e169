"""Finding and streaming scenes: one entry point over every source format, and an account of every
path it is given: each file is read, passed over by a stated rule, or refused with its reason.

Each format module offers ``is_source(path) -> bool``, which decides from the name and location
alone whether a path *looks like* its data (never by parsing it, so a broken file is still claimed
and fails loudly), and ``read_source(path) -> Iterator[Scene]``. The rules: :doc:`/data`, "Which
files are read"."""

from __future__ import annotations

import glob
import importlib
import logging
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from navsds.datasets.errors import DataError
from navsds.datasets.types import Scene

log = logging.getLogger(__name__)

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

#: What each format reads, as the error for an unrecognised file lists it.
FORMAT_FILES: dict[str, str] = {
    "womd": "*.tfrecord, *.tfrecord-NNNNN-of-NNNNN",
    "womd-json": "*.json (GPUDrive or Nocturne layout)",
    "av2": "scenario_*.parquet or its folder; a sensor-log folder with annotations.feather",
    "scenarionet": "*.pkl",
    "ethucy": "*.txt",
}

#: File-name stems (lower-case) of documentation that data folders ship: never data, whatever the suffix.
DOCUMENTATION_STEMS = frozenset(
    {"readme", "source", "license", "licence", "notice", "changelog", "changes", "authors", "copying", "citation"}
)


def format_module(name: str) -> ModuleType:
    """The module implementing format ``name``."""
    try:
        return importlib.import_module(FORMAT_MODULES[name])
    except KeyError:
        raise ValueError(f"unknown format {name!r}; choose one of {', '.join(FORMATS)}") from None


def detect_format(path: Path, named: bool = False) -> str | None:
    """The name of the format whose data ``path`` looks like (by name and location), or None
    (``named``: see :func:`pass_over_reason`)."""
    path = Path(path)
    if pass_over_reason(path, named) is not None:
        return None
    for name in FORMAT_MODULES:
        if format_module(name).is_source(path):
            return name
    return None


def pass_over_reason(path: Path, named: bool = False) -> str | None:
    """Why ``path`` is not data by rule, before any format is asked, or None.

    The rules: hidden files and folders (``.git``, ``.DS_Store``, macOS ``._*`` forks), except a path
    the user ``named`` explicitly; documentation by its stem (:data:`DOCUMENTATION_STEMS`:
    ``README.txt``, ``SOURCE.md``, ``LICENSE``, ...); and the companion files a format reads only
    together with its source (``companion(path)`` of each format module: ScenarioNet's index
    pickles, AV2's map archives and log tables).
    """
    path = Path(path)
    if path.name.startswith(".") and not named:
        return "hidden"
    if path.is_file() and path.name.split(".")[0].lower() in DOCUMENTATION_STEMS:
        return "documentation"
    for name in FORMAT_MODULES:
        companion = getattr(format_module(name), "companion", None)
        reason = companion(path) if companion is not None else None
        if reason is not None:
            return reason
    return None


@dataclass(frozen=True)
class SkippedFile:
    """A file that gave no scenes, and why.

    Attributes:
        path: the file (or folder source).
        reason: the rule that passed it over, or the error that stopped its reading.
        scenes_read: scenes it gave before the error (a TFRecord can fail at its fifth record).
    """

    path: str
    reason: str
    scenes_read: int = 0


@dataclass
class SourceReport:
    """What reading a set of paths did with every file it met.

    Attributes:
        read: the sources read to their end, in order.
        passed_over: files that are not data by rule (README, SOURCE.md, index pickles, files of
            another format than the one asked for); listed at debug level as they are met.
        bad: sources that look like data but failed to read, skipped because ``skip_bad`` was asked
            (without it the first one stops the reading with its :class:`DataError`).
        scenes: scenes yielded.
    """

    read: list[str] = field(default_factory=list)
    passed_over: list[SkippedFile] = field(default_factory=list)
    bad: list[SkippedFile] = field(default_factory=list)
    scenes: int = 0

    def describe(self) -> str:
        """One line of counts, then a line per skipped bad file (``path: reason``)."""
        files = len(self.read) + len(self.bad)
        line = f"{self.scenes} scenes from {files} data file{'s' * (files != 1)}"
        if self.bad:
            line += f"; {len(self.bad)} skipped as unreadable (--skip-bad):"
        lines = [line]
        for bad in self.bad:
            after = f" (after {bad.scenes_read} scenes)" if bad.scenes_read else ""
            lines.append(f"  {bad.path}{after}: {bad.reason}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """The report as JSON-ready counts and lists: ``{"files_read", "scenes", "passed_over", "skipped_bad"}``."""
        return {
            "files_read": len(self.read),
            "scenes": self.scenes,
            "passed_over": len(self.passed_over),
            "skipped_bad": [
                {"path": b.path, "reason": b.reason, "scenes_read": b.scenes_read} for b in self.bad
            ],
        }

    def merge(self, other: SourceReport) -> SourceReport:
        """A new report holding both (e.g. the training and the test data of one run)."""
        return SourceReport(
            self.read + other.read,
            self.passed_over + other.passed_over,
            self.bad + other.bad,
            self.scenes + other.scenes,
        )


def _as_list(paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]]) -> list[str | os.PathLike[str]]:
    return [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)


def _expand(path: str | os.PathLike[str]) -> tuple[list[Path], bool]:
    """The paths a given path stands for, and whether it was a glob (whose hits are found, not named)."""
    text = os.fspath(path)
    if any(ch in text for ch in "*?["):
        hits = sorted(glob.glob(text, recursive=True))
        if not hits:
            raise FileNotFoundError(f"no file matches {text!r}")
        return [Path(h) for h in hits], True
    p = Path(text)
    if not p.exists():
        raise FileNotFoundError(f"no such file or directory: {text!r}")
    return [p], False


def _formats_read(format: str) -> str:
    names = FORMAT_MODULES if format == "auto" else [format]
    return "; ".join(f"{n}: {FORMAT_FILES[n]}" for n in names)


def _classify(path: Path, format: str, named: bool = False) -> tuple[str | None, str | None]:
    """(format claiming ``path``, None) or (None, the reason it is not a source of ``format``)."""
    reason = pass_over_reason(path, named)
    if reason is not None:
        return None, reason
    found = detect_format(path, named)
    if format == "auto" or found is None:
        if found is not None:
            return found, None
        if path.is_dir():
            return None, "a folder that is no source itself"
        suffix = path.suffix or "(no suffix)"
        return None, f"no format reads {suffix} files"
    if found == format:
        return found, None
    # --format asks for one format: another format's data is not this run's data
    if format_module(format).is_source(path):
        return format, None
    return None, f"{found} data, not {format}"


def iter_sources(
    paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]],
    format: str = "auto",
    report: SourceReport | None = None,
) -> Iterator[tuple[str, Path]]:
    """(format, path) for every source under ``paths`` (files, folders or globs), sorted, lazily.

    A folder that is itself a source (an AV2 log) is not descended into. Inside a folder or a glob,
    paths that are not data by rule (:func:`pass_over_reason`, or no format claims them) are passed
    over, logged at debug level and listed in ``report.passed_over``.

    Raises:
        FileNotFoundError: a given path that does not exist, or a glob that matches nothing.
        DataError: a file named explicitly that no format reads (naming it and why), or a given
            folder or glob under which no file looks like data.
    """
    if format != "auto":
        format_module(format)  # fail early on a bad name
    report = SourceReport() if report is None else report
    for given in _as_list(paths):
        roots, is_glob = _expand(given)
        found = 0
        passed_before = len(report.passed_over)
        for root in roots:
            name, reason = _classify(root, format, named=not is_glob)
            if name is not None:
                found += 1
                yield name, root
            elif is_glob or root.is_dir():
                # a glob's hits are found, not named: they pass over by rule like a folder's files;
                # a folder named explicitly is walked even if hidden by name
                for item in _walk(root, format, report, None if not is_glob else reason, named=not is_glob):
                    found += 1
                    yield item
            else:
                raise DataError(
                    root,
                    f"no reader recognises this file ({reason}); formats read: {_formats_read(format)}. "
                    "A folder or a quoted glob ('dir/*') passes non-data files over by rule instead",
                )
        if not found:
            passed = report.passed_over[passed_before:]
            listed = ", ".join(f"{Path(p.path).name} ({p.reason})" for p in passed[:5])
            more = f" and {len(passed) - 5} more" if len(passed) > 5 else ""
            raise DataError(
                os.fspath(given),
                f"no data file found ({len(passed)} passed over: {listed or 'none'}{more}); "
                f"formats read: {_formats_read(format)}",
            )


def _walk(
    path: Path, format: str, report: SourceReport, reason: str | None, named: bool = False
) -> Iterator[tuple[str, Path]]:
    """The sources under ``path``, which no format claims (``reason`` says why; ``named``: the
    user named this folder, so it is walked whatever its name)."""
    if path.is_dir() and (named or reason != "hidden"):
        for child in sorted(path.iterdir()):
            name, why = _classify(child, format)
            if name is not None:
                yield name, child
            else:
                yield from _walk(child, format, report, why)
        return
    log.debug("%s: passed over: %s", path, reason)
    report.passed_over.append(SkippedFile(os.fspath(path), reason or "not data"))


def iter_scenes(
    paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]],
    format: str = "auto",
    *,
    skip_bad: bool = False,
    report: SourceReport | None = None,
) -> Iterator[Scene]:
    """Every scene under ``paths``, one at a time (see :func:`iter_sources`).

    Args:
        skip_bad: a source that looks like data but fails to read (a :class:`DataError`, or an
            operating-system error opening it) is skipped, logged as a warning and listed in
            ``report.bad`` with the scenes it gave before failing; without it the error stops the
            reading.
        report: filled as the stream is consumed (sources read, passed over, skipped).

    Raises:
        DataError: a source fails to read (without ``skip_bad``), or what :func:`iter_sources` raises.
        FileNotFoundError: see :func:`iter_sources`.
    """
    report = SourceReport() if report is None else report
    for name, source in iter_sources(paths, format, report):
        reader = format_module(name).read_source(source)
        count = 0
        while True:
            try:
                scene = next(reader)
            except StopIteration:
                report.read.append(os.fspath(source))
                break
            except (DataError, OSError) as exc:
                error = exc if isinstance(exc, DataError) else DataError(exc.filename or source, f"cannot read: {exc}")
                if not skip_bad:
                    if error is exc:
                        raise
                    raise error from exc
                log.warning("skipping %s: %s", source, error)
                reason = error.detail if error.file == os.fspath(source) else str(error)
                report.bad.append(SkippedFile(os.fspath(source), reason, count))
                break
            count += 1
            report.scenes += 1
            yield scene


def read_scenes(
    paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]],
    format: str = "auto",
    *,
    skip_bad: bool = False,
) -> tuple[list[Scene], SourceReport]:
    """Every scene under ``paths`` in a list, with the report of what was read and skipped (the
    form a command takes its data in: it prints or writes ``report.describe()``)."""
    report = SourceReport()
    scenes = list(iter_scenes(paths, format, skip_bad=skip_bad, report=report))
    return scenes, report


def load_scenes(
    paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]], format: str = "auto"
) -> list[Scene]:
    """All scenes under ``paths`` in a list; raises if there are none."""
    scenes = list(iter_scenes(paths, format))
    if not scenes:
        raise FileNotFoundError(f"no {format if format != 'auto' else ''} scenes found under {paths!r}")
    return scenes
