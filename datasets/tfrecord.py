"""TFRecord files: a streaming reader and writer of the record framing, with CRC-32C checks, so WOMD
shards are read without TensorFlow, record by record in memory bounded by the largest record
(uncompressed files only, as WOMD ships them; the framing: :doc:`/data`).

CRC-32C comes from the ``google-crc32c`` package (C, hardware accelerated) where it is installed;
otherwise a pure-Python table-driven implementation gives the same values, far slower
(bench/README.md).
"""

from __future__ import annotations

import logging
import os
import struct
from collections.abc import Callable, Iterable, Iterator

from navsds.datasets.errors import DataError

logger = logging.getLogger(__name__)

_MASK_DELTA = 0xA282EAD8
_U32 = 0xFFFFFFFF
_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")

# Reflected CRC-32C polynomial (0x1EDC6F41 bit-reversed).
_POLY = 0x82F63B78


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ _POLY if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def crc32c_python(data: bytes | bytearray | memoryview) -> int:
    """CRC-32C of ``data`` in pure Python (table-driven, one byte per step); the fallback backend."""
    table = _TABLE
    crc = _U32
    for byte in bytes(data):
        crc = table[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ _U32


try:
    import google_crc32c as _google_crc32c
except ImportError:  # optional accelerated backend
    _google_crc32c = None

if _google_crc32c is not None and _google_crc32c.implementation == "c":
    _crc32c_fast: Callable[[bytes], int] = _google_crc32c.value
    #: Which CRC-32C implementation :func:`crc32c` uses: "google-crc32c" or "python".
    CRC32C_BACKEND = "google-crc32c"
else:
    # google-crc32c without its C extension is itself pure Python; ours is no slower.
    _crc32c_fast = crc32c_python
    CRC32C_BACKEND = "python"


def crc32c(data: bytes | bytearray | memoryview) -> int:
    """CRC-32C (Castagnoli) of ``data`` as an unsigned 32-bit int; ``crc32c(b"123456789") == 0xE3069283``."""
    return _crc32c_fast(bytes(data))


def masked_crc32c(data: bytes | bytearray | memoryview) -> int:
    """The TFRecord-masked CRC-32C of ``data``: rotate right by 15 bits, add 0xa282ead8 (mod 2**32)."""
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & _U32


def iter_records(path: str | os.PathLike[str], *, verify: bool = True) -> Iterator[tuple[int, bytes]]:
    """Stream the records of the TFRecord file ``path`` as ``(record index, payload)``, lazily.

    Args:
        path: an uncompressed TFRecord file.
        verify: check both CRCs of every record (default). Without it the framing is still checked
            for truncation.

    Raises:
        DataError: naming ``path``, the 0-based record index and the failing part of the frame:
            field "length" (header cut short), "length_crc" (header CRC missing or wrong), "data"
            (payload cut short) or "data_crc" (footer missing or payload CRC wrong).
    """
    path = os.fspath(path)
    with open(path, "rb") as f:
        try:
            size: int | None = os.fstat(f.fileno()).st_size
        except OSError:  # not a regular file (pipe, socket): no size to check lengths against
            size = None
        index = 0
        offset = 0
        while True:
            header = f.read(_HEADER.size)
            if not header:
                return
            if len(header) < _HEADER.size:
                field = "length" if len(header) < 8 else "length_crc"
                raise DataError(
                    path,
                    f"truncated record header at byte {offset}: {len(header)} of {_HEADER.size} bytes",
                    record=index,
                    field=field,
                )
            length, length_crc = _HEADER.unpack(header)
            if verify and masked_crc32c(header[:8]) != length_crc:
                raise DataError(
                    path,
                    f"length CRC mismatch at byte {offset} (stored {length_crc:#010x}, "
                    f"computed {masked_crc32c(header[:8]):#010x}); the file is corrupt or not a TFRecord",
                    record=index,
                    field="length_crc",
                )
            start = offset + _HEADER.size
            # Checking against the file size first keeps a corrupt length from allocating a huge buffer.
            if size is not None and length > size - start:
                raise DataError(
                    path,
                    f"truncated payload: record declares {length} bytes, {max(size - start, 0)} remain",
                    record=index,
                    field="data",
                )
            data = f.read(length)
            if len(data) < length:
                raise DataError(
                    path, f"truncated payload: {len(data)} of {length} bytes", record=index, field="data"
                )
            footer = f.read(_FOOTER.size)
            if len(footer) < _FOOTER.size:
                raise DataError(
                    path,
                    f"truncated record footer: {len(footer)} of {_FOOTER.size} bytes",
                    record=index,
                    field="data_crc",
                )
            if verify:
                (data_crc,) = _FOOTER.unpack(footer)
                computed = masked_crc32c(data)
                if computed != data_crc:
                    raise DataError(
                        path,
                        f"data CRC mismatch (stored {data_crc:#010x}, computed {computed:#010x})",
                        record=index,
                        field="data_crc",
                    )
            yield index, data
            index += 1
            offset = start + length + _FOOTER.size


def frame_record(payload: bytes) -> bytes:
    """``payload`` framed as one TFRecord record (header, data, footer) with correct CRCs."""
    length = struct.pack("<Q", len(payload))
    return length + _FOOTER.pack(masked_crc32c(length)) + payload + _FOOTER.pack(masked_crc32c(payload))


def write_records(path: str | os.PathLike[str], payloads: Iterable[bytes]) -> int:
    """Write ``payloads`` to a new uncompressed TFRecord file at ``path``; returns the record count."""
    count = 0
    with open(path, "wb") as f:
        for payload in payloads:
            f.write(frame_record(bytes(payload)))
            count += 1
    logger.debug("wrote %d records to %s", count, os.fspath(path))
    return count


__all__ = [
    "CRC32C_BACKEND",
    "crc32c",
    "crc32c_python",
    "frame_record",
    "iter_records",
    "masked_crc32c",
    "write_records",
]
