"""Writing an experiment's tables (and figures, through :func:`replacing`) as it goes: each file is
replaced whole (written beside it, then renamed), so a reader, or a Ctrl-C during the write, never
meets a half-written file and an interrupted run keeps the last complete one; and keeping the
finished units of work (:class:`RunProgress`) so that ``--resume`` continues such a run."""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import logging
import os
import re
import shutil
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from navsds.datasets.types import Scene

log = logging.getLogger(__name__)


@contextlib.contextmanager
def replacing(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` to write to; on success rename it onto ``path``, on an
    exception (Ctrl-C included) delete it, so ``path`` is always the old file or the complete new one.

    The temporary name keeps the suffix (``x.png`` -> ``x.tmp.png``): writers that pick the format
    from the name (matplotlib's ``savefig``, PIL) still see it.
    """
    path = Path(path)
    tmp = path.with_name(f"{path.stem}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_csv(path: Path, rows: Iterable[Mapping[str, Any]], columns: Sequence[str], float_format: str = ".6g") -> None:
    """``rows`` as a CSV with ``columns`` (floats written with ``float_format``), replacing ``path``."""
    with replacing(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(columns))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: format(v, float_format) if isinstance(v, float) else v for k, v in row.items()})


def write_text(path: Path, text: str) -> None:
    """``text`` into ``path``, replacing it whole."""
    with replacing(path) as tmp:
        tmp.write_text(text)


# --------------------------------------------------------------------------------------------------
# Resuming an interrupted run


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (Path, os.PathLike)):
        return os.fspath(value)
    raise TypeError(f"cannot describe a run by a {type(value).__name__}")


def _normalise(record: Mapping[str, Any]) -> dict[str, Any]:
    """``record`` as JSON reads it back (tuples as lists), so a saved and a fresh one compare equal."""
    return json.loads(json.dumps(record, default=_jsonable, sort_keys=True))


def fingerprint_scenes(scenes: Iterable[Scene] | None) -> str | None:
    """A digest of what ``scenes`` hold (ids, sources, shapes, time steps, valid masks and positions),
    so a run resumes only on the data it started on; None for None."""
    if scenes is None:
        return None
    digest = hashlib.sha256()
    for scene in scenes:
        t = scene.tracks
        digest.update(f"{scene.id}\0{scene.source}\0{t.num_agents}\0{t.num_steps}\0{t.dt!r}\0".encode())
        digest.update(np.ascontiguousarray(t.valid).tobytes())
        digest.update(np.ascontiguousarray(t.positions).tobytes())
    return digest.hexdigest()


def fingerprint_files(paths: Iterable[str | os.PathLike[str]]) -> str:
    """A digest of the names and bytes of the files ``paths``."""
    digest = hashlib.sha256()
    for path in paths:
        data = Path(path).read_bytes()
        digest.update(f"{Path(path).name}\0{len(data)}\0".encode())
        digest.update(hashlib.sha256(data).digest())
    return digest.hexdigest()


class RunProgress:
    """The finished units of work of a run (a model on an agent type, a model on a scene), kept beside
    its outputs under ``<out>/.progress/<name>/`` so that an interrupted run continues, with
    ``resume=True``, from what it finished.

    A unit is saved whole, its arrays then its rows (each file replaced whole, the rows file last:
    it marks the unit done), before the outputs that show it are rewritten; an interruption at any
    moment leaves either the complete unit or none of it. The folder also keeps the run's
    ``fingerprint`` (its settings and a digest of its data): resuming with other settings is refused,
    and a run without ``resume`` starts over, discarding what an earlier run left.

    Raises:
        ValueError: ``resume`` with a fingerprint that differs from the saved one (naming the keys).
    """

    def __init__(
        self, out_dir: str | os.PathLike[str], name: str, fingerprint: Mapping[str, Any], resume: bool = False
    ) -> None:
        self.folder = Path(out_dir) / ".progress" / name
        self.fingerprint = _normalise(fingerprint)
        manifest = self.folder / "manifest.json"
        if resume and manifest.is_file():
            saved = json.loads(manifest.read_text())
            if saved != self.fingerprint:
                keys = set(saved) | set(self.fingerprint)
                differ = sorted(k for k in keys if saved.get(k) != self.fingerprint.get(k))
                raise ValueError(
                    f"{out_dir}: cannot resume: its finished work was made with other settings or data "
                    f"({', '.join(differ)} differ); run without --resume to start over, or choose another --out"
                )
        else:
            if resume:
                log.info("%s: nothing to resume; starting from the beginning", out_dir)
            shutil.rmtree(self.folder, ignore_errors=True)
            self.folder.mkdir(parents=True)
            write_text(manifest, json.dumps(self.fingerprint, sort_keys=True, indent=1) + "\n")
        self.restored = 0

    def _file(self, key: str, suffix: str) -> Path:
        return self.folder / (re.sub(r"[^A-Za-z0-9_.-]", "_", key) + suffix)

    def done(self, key: str) -> bool:
        """Whether unit ``key`` was finished and saved."""
        return self._file(key, ".json").is_file()

    def save(self, key: str, rows: list[dict[str, Any]], arrays: Mapping[str, np.ndarray] | None = None) -> None:
        """Save unit ``key``: its table ``rows`` (floats kept exactly) and named ``arrays``."""
        if arrays:
            with replacing(self._file(key, ".npz")) as tmp:
                np.savez(tmp, **{k: np.asarray(v) for k, v in arrays.items()})
        write_text(self._file(key, ".json"), json.dumps({"key": key, "rows": rows}, default=_jsonable) + "\n")

    def load(self, key: str) -> tuple[list[dict[str, Any]], dict[str, np.ndarray]]:
        """(rows, arrays) of the finished unit ``key``, exactly as saved."""
        record = json.loads(self._file(key, ".json").read_text())
        if record["key"] != key:
            raise ValueError(f"{self._file(key, '.json')}: holds unit {record['key']!r}, not {key!r}")
        npz = self._file(key, ".npz")
        arrays: dict[str, np.ndarray] = {}
        if npz.is_file():
            with np.load(npz) as data:
                arrays = {k: data[k] for k in data.files}
        self.restored += 1
        return record["rows"], arrays
