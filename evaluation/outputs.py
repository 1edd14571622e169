"""Writing an experiment's tables (and figures, through :func:`replacing`) as it goes: each file is
replaced whole (written beside it, then renamed), so a reader, or a Ctrl-C during the write, never
meets a half-written file and an interrupted run keeps the last complete one."""

from __future__ import annotations

import contextlib
import csv
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any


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
