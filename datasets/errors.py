"""The one error type of the data layer: it names the file, the record and the field."""

from __future__ import annotations

import os


class DataError(ValueError):
    """Malformed input data.

    The message always reads ``<file>: record <record>: field <field>: <problem>`` (record and field
    omitted where they do not apply), and the parts are kept as attributes so callers and tests can
    check which file, record and field failed.
    """

    def __init__(
        self,
        file: str | os.PathLike[str],
        problem: str,
        *,
        record: int | str | None = None,
        field: str | None = None,
    ) -> None:
        self.file = os.fspath(file)
        self.record = record
        self.field = field
        self.problem = problem
        parts = []
        if record is not None:
            parts.append(f"record {record}")
        if field is not None:
            parts.append(f"field {field!r}")
        parts.append(problem)
        #: The message without the file: ``record <record>: field <field>: <problem>``.
        self.detail = ": ".join(parts)
        super().__init__(f"{self.file}: {self.detail}")
