"""TFRecord framing, without TensorFlow.

Each record: 8-byte little-endian length, masked CRC32C of those 8 bytes, the payload,
masked CRC32C of the payload; mask ``((c >> 15) | (c << 17)) + 0xA282EAD8`` (mod 2^32).
A file cannot be indexed without reading every length, so readers scan it front to back.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

MASK_DELTA = 0xA282EAD8


class RecordError(ValueError):
    """A record that fails its CRC or is cut short; ``code`` is the rule that reports it."""

    code = "F207"


def _crc32c(data: bytes) -> int:
    try:
        import crc32c
    except ImportError:  # pragma: no cover - the package is a dependency; keep a slow path anyway
        return _crc32c_table(data)
    return crc32c.crc32c(data)


_TABLE: list[int] = []


def _crc32c_table(data: bytes) -> int:
    if not _TABLE:
        for i in range(256):
            c = i
            for _ in range(8):
                c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
            _TABLE.append(c)
    c = 0xFFFFFFFF
    for b in data:
        c = _TABLE[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def masked_crc(data: bytes) -> int:
    c = _crc32c(data)
    return (((c >> 15) | (c << 17)) + MASK_DELTA) & 0xFFFFFFFF


@dataclass(frozen=True)
class Record:
    index: int
    offset: int  # of the payload
    length: int


def _open(path: Path):
    """A shard opened as a regular file only (docs/security.md): a FIFO or device named like a
    shard is refused at once instead of blocking or reading for ever."""
    from democli.safepath import open_regular

    return os.fdopen(open_regular(path, follow_symlinks=True), "rb")


def scan(path: Path) -> tuple[list[Record], str | None]:
    """Every record's place, checking the length CRCs only (payloads are skipped, not read).

    Returns the records before the first framing error and that error's description.
    """
    records: list[Record] = []
    with _open(path) as fh:
        size = os.fstat(fh.fileno()).st_size
        pos = 0
        while pos < size:
            header = fh.read(12)
            if len(header) < 12:
                return records, f"record {len(records)} at byte {pos}: file ends inside its header"
            length, crc = struct.unpack("<QI", header)
            if masked_crc(header[:8]) != crc:
                return records, f"record {len(records)} at byte {pos}: the length's CRC32C does not match"
            if pos + 12 + length + 4 > size:
                return records, f"record {len(records)} at byte {pos}: file ends inside its payload"
            records.append(Record(len(records), pos + 12, length))
            pos += 12 + length + 4
            fh.seek(pos)
    return records, None


def iter_records(path: Path) -> Iterator[tuple[int, bytes | RecordError]]:
    """(index, payload) front to back, both CRCs checked; a bad payload is yielded as its error
    (later records are still reachable), a broken length raises (they are not)."""
    with _open(path) as fh:
        size = os.fstat(fh.fileno()).st_size
        index = 0
        while True:
            header = fh.read(12)
            if not header:
                return
            if len(header) < 12:
                raise RecordError(f"record {index}: file ends inside its header")
            length, crc = struct.unpack("<QI", header)
            if masked_crc(header[:8]) != crc:
                raise RecordError(f"record {index}: the length's CRC32C does not match")
            # Checked before reading: a forged length with a valid CRC must not allocate it.
            if fh.tell() + length + 4 > size:
                raise RecordError(f"record {index}: file ends inside its payload")
            data = fh.read(length + 4)
            if len(data) < length + 4:
                raise RecordError(f"record {index}: file ends inside its payload")
            payload = data[:length]
            if masked_crc(payload) != struct.unpack("<I", data[length:])[0]:
                yield (
                    index,
                    RecordError(f"record {index}: the payload's CRC32C does not match (bytes changed after writing)"),
                )
            else:
                yield index, payload
            index += 1


def iter_payloads(path: Path, verify: bool = True) -> Iterator[bytes]:
    """Plain sequential read of every payload: the baseline readers are measured against."""
    with _open(path) as fh:
        size = os.fstat(fh.fileno()).st_size
        while True:
            header = fh.read(12)
            if len(header) < 12:
                return
            length = struct.unpack("<Q", header[:8])[0]
            if fh.tell() + length + 4 > size:
                raise RecordError("a record's length runs past the end of the file")
            data = fh.read(length + 4)
            if verify and masked_crc(data[:length]) != struct.unpack("<I", data[length:])[0]:
                raise RecordError("payload CRC32C mismatch")
            yield data[:length]


def write_records(path: Path, payloads) -> None:
    """Write payloads as a TFRecord file (tests and benchmarks build shards with it)."""
    with open(path, "wb") as fh:
        for p in payloads:
            header = struct.pack("<Q", len(p))
            fh.write(header + struct.pack("<I", masked_crc(header)) + p + struct.pack("<I", masked_crc(p)))
