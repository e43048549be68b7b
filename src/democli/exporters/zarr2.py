"""Zarr format v2, uncompressed, written by hand (diffusion_policy pins zarr 2.x; zarr-python 3
writes v3 unless told otherwise). A group is a folder with ``.zgroup``; an array a folder with
``.zarray`` and one file per chunk named by its chunk indices joined with ``.``; edge chunks are
written full size (zarr v2 pads them), in C order."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def group(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    (path / ".zgroup").write_text(json.dumps({"zarr_format": 2}) + "\n", encoding="utf-8")
    return path


class ArrayWriter:
    """An array chunked along its first axis, appended to a block at a time (bounded memory)."""

    def __init__(self, path: Path, frame_shape: tuple[int, ...], dtype, chunk0: int):
        self.path = path
        self.frame_shape = tuple(int(d) for d in frame_shape)
        self.dtype = np.dtype(dtype)
        self.chunk0 = max(1, int(chunk0))
        self.rows = 0
        self.index = 0
        self.pending: list[np.ndarray] = []
        self.held = 0
        path.mkdir(parents=True, exist_ok=True)

    def _flush(self, final: bool) -> None:
        if not self.pending:
            return
        data = np.concatenate(self.pending) if len(self.pending) > 1 else self.pending[0]
        rest = ".0" * len(self.frame_shape)
        pos = 0
        while len(data) - pos >= self.chunk0 or (final and pos < len(data)):
            block = data[pos : pos + self.chunk0]
            if len(block) < self.chunk0:
                pad = np.zeros((self.chunk0 - len(block), *self.frame_shape), dtype=self.dtype)
                block = np.concatenate([block, pad])
            (self.path / f"{self.index}{rest}").write_bytes(np.ascontiguousarray(block).tobytes())
            self.index += 1
            pos += self.chunk0
        left = data[pos:]
        self.pending = [left] if len(left) else []
        self.held = len(left)

    def append(self, block: np.ndarray) -> None:
        block = np.asarray(block, dtype=self.dtype).reshape(-1, *self.frame_shape)
        self.pending.append(block)
        self.held += len(block)
        self.rows += len(block)
        if self.held >= self.chunk0:
            self._flush(False)

    def skip(self, chunks: int) -> None:
        """``chunks`` whole chunks written elsewhere (``write_chunks``) follow the rows appended so far,
        which must end on a chunk boundary."""
        if chunks and self.held:
            raise ValueError(f"{self.path}: {self.held} rows pending before chunks written elsewhere")
        self.index += chunks
        self.rows += chunks * self.chunk0

    def close(self) -> None:
        self._flush(True)
        fill = 0 if self.dtype.kind in "iub" else 0.0
        meta = {
            "chunks": [self.chunk0, *self.frame_shape],
            "compressor": None,
            "dtype": self.dtype.str,
            "fill_value": fill,
            "filters": None,
            "order": "C",
            "shape": [self.rows, *self.frame_shape],
            "zarr_format": 2,
        }
        (self.path / ".zarray").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")


def write_chunks(path: Path, rows: np.ndarray, start: int, chunk0: int) -> tuple[np.ndarray, int, np.ndarray]:
    """The whole chunks of an array's rows ``start`` .. ``start + len(rows)`` written into ``path``
    (as ``ArrayWriter`` writes them); returns the rows before the first of them, how many there
    are, and the rows after the last: an ``ArrayWriter`` appends the first, ``skip``s the chunks
    and appends the last, so the array's bytes are the same as if it had appended every row."""
    first = -(-start // chunk0) * chunk0  # the first chunk boundary at or after start
    end = start + len(rows)
    last = (end // chunk0) * chunk0
    if first >= last:  # no whole chunk inside these rows
        return rows, 0, rows[:0]
    rest = ".0" * (rows.ndim - 1)
    for lo in range(first, last, chunk0):
        block = np.ascontiguousarray(rows[lo - start : lo - start + chunk0])
        (path / f"{lo // chunk0}{rest}").write_bytes(block.tobytes())
    return rows[: first - start], (last - first) // chunk0, rows[last - start :]


def array(path: Path, data: np.ndarray, chunk0: int) -> None:
    data = np.asarray(data)
    w = ArrayWriter(path, data.shape[1:], data.dtype, chunk0)
    w.append(data)
    w.close()


def read(path: Path) -> np.ndarray:
    """Read an array written by ``array`` (what the layout check uses when zarr is absent)."""
    meta = json.loads((path / ".zarray").read_text(encoding="utf-8"))
    shape, chunks = meta["shape"], meta["chunks"]
    dtype = np.dtype(meta["dtype"])
    out = np.zeros(shape, dtype=dtype)
    rest = ".0" * (len(shape) - 1)
    for i, start in enumerate(range(0, shape[0], chunks[0])):
        block = np.frombuffer((path / f"{i}{rest}").read_bytes(), dtype=dtype).reshape(chunks)
        out[start : start + chunks[0]] = block[: shape[0] - start]
    return out
