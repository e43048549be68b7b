"""Write one episode in the canonical layout (DESIGN §3).

Used by ``synth``, by tests and by stages that rewrite an episode (a repair, a resample).
The writer stores what it is given without validating it against a contract: fault
injection needs to write files that are wrong on purpose (unequal lengths, a float64 key,
an external link, a metadata string that is not JSON).
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import Any, Mapping

import numpy as np

ArrayOrLink = Any  # np.ndarray, or an h5py link object stored as-is


def write_episode(
    path: Path,
    *,
    timestamps: np.ndarray,
    observations: Mapping[str, ArrayOrLink],
    actions: Mapping[str, ArrayOrLink] | np.ndarray,
    metadata: dict | str | None,
    observation_timestamps: Mapping[str, np.ndarray] | None = None,
    raw: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None,
    compression_level: int = 4,
    steps: Mapping[str, np.ndarray] | None = None,
) -> None:
    """Write an episode file at ``path``, atomically.

    ``actions`` as a single array writes the seeds' variant (``/actions`` as one dataset).
    A value that is an ``h5py.ExternalLink`` or ``h5py.SoftLink`` is stored as that link.
    ``metadata`` as a dict is stored as sorted-key JSON; a str is stored verbatim; None
    writes no attribute. The same content always gives the same bytes.
    """
    import h5py  # heavy; keep `democli --help` fast

    path = Path(path)
    # HDF5 builds the file in memory and never touches the disk: a write that fails inside HDF5
    # (a full disk) leaves the library with a half-closed file it tries to flush again at exit,
    # which crashed an in-process run (-j 0) with SIGSEGV after its error line. The bytes are
    # identical to a file HDF5 writes itself; the disk is written below by plain os.write, where
    # a full disk is an ordinary OSError (a run error, docs/security.md).
    with h5py.File(f"democli-{os.getpid()}-{secrets.token_hex(8)}", "w", driver="core", backing_store=False) as f:
        _put(f, "timestamps", np.asarray(timestamps, dtype=np.float64), compression_level)
        group = f.create_group("observations")
        for key in sorted(observations):
            _put(group, key, observations[key], compression_level)
        if observation_timestamps:
            group = f.create_group("observation_timestamps")
            for key in sorted(observation_timestamps):
                _put(group, key, np.asarray(observation_timestamps[key], dtype=np.float64), compression_level)
        if isinstance(actions, Mapping):
            group = f.create_group("actions")
            for key in sorted(actions):
                _put(group, key, actions[key], compression_level)
        else:
            _put(f, "actions", actions, compression_level)
        if steps:  # per-step signals (reward, done, success): /steps/<signal>
            group = f.create_group("steps")
            for key in sorted(steps):
                _put(group, key, np.asarray(steps[key]), compression_level)
        if raw:
            group = f.create_group("raw")
            for stream in sorted(raw):
                data, stamps = raw[stream]
                sub = group.create_group(stream)
                _put(sub, "data", data, compression_level)
                _put(sub, "timestamps", np.asarray(stamps, dtype=np.float64), compression_level)
        if metadata is not None:
            text = metadata if isinstance(metadata, str) else json.dumps(metadata, sort_keys=True)
            f.attrs.create("metadata", text, dtype=h5py.string_dtype("utf-8"))
        f.flush()
        image = memoryview(f.id.get_file_image())
    _write_file(path, image)


def _write_file(path: Path, data: memoryview) -> None:
    """data as the file at path, atomically: written to a unique name beside it (created
    O_EXCL, never through a link, with the user's usual permissions; mkstemp would leave it
    0600), then renamed over path. On any error the temporary file is removed and the error
    raised, so a crash or a full disk leaves no half-written file under path."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o666)
    try:
        try:
            done = 0
            while done < len(data):
                done += os.write(fd, data[done:])
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.filename is None:
            exc.filename = str(tmp)  # os.write names no file; the run error names the output
        raise


def is_image(array: np.ndarray | StoredFrames) -> bool:
    """Whether an array is a stack of frames (colour uint8 or depth) that is stored compressed."""
    if array.dtype == np.uint8 and array.ndim == 4 and array.shape[-1] == 3:
        return True
    return array.dtype in (np.uint16, np.float32) and array.ndim == 3 and array.shape[1] >= 16 and array.shape[2] >= 16


class StoredFrames:
    """Frames of an image stack still compressed in an open file, by index: what a stage that
    rewrites an episode (clean's repairs) passes for a camera whose frames it only keeps, drops,
    repeats or reorders. Indexing by a slice or an integer array gives another ``StoredFrames``;
    ``write_episode`` copies the frames' compressed chunks as they are (neither decompressed nor
    compressed again: most of a rewrite's cost) when the stack is stored as it stores one, a
    frame a chunk, gzip at its level, shuffled; anything else reads them (``np.asarray``)."""

    def __init__(self, dataset: Any, index: np.ndarray | None = None):
        self.dataset = dataset  # an h5py.Dataset of the open source file
        self.index = np.arange(dataset.shape[0], dtype=np.int64) if index is None else index
        self.dtype = dataset.dtype
        self.shape = (len(self.index), *dataset.shape[1:])
        self.ndim = len(self.shape)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, key: Any) -> Any:
        if isinstance(key, slice) or (isinstance(key, np.ndarray) and key.ndim == 1 and key.dtype.kind in "iub"):
            return StoredFrames(self.dataset, self.index[key])  # a slice, indices or a mask of frames
        return np.asarray(self)[key]

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        whole = self.dataset[()]
        frames = whole if np.array_equal(self.index, np.arange(len(whole))) else whole[self.index]
        return frames if dtype is None else frames.astype(dtype)

    def copyable(self, compression_level: int) -> bool:
        ds = self.dataset
        return bool(
            is_image(self)
            and ds.chunks == (1, *ds.shape[1:])
            and ds.compression == "gzip"
            and ds.compression_opts == compression_level
            and ds.shuffle
            and not ds.fletcher32
            and ds.scaleoffset is None
        )

    def copy_into(self, group: Any, name: str, compression_level: int) -> None:
        out = group.create_dataset(
            name,
            shape=self.shape,
            dtype=self.dtype,
            chunks=(1, *self.shape[1:]),
            compression="gzip",
            compression_opts=compression_level,
            shuffle=True,
            track_times=False,
        )
        rest = (0,) * (self.ndim - 1)
        for i, j in enumerate(self.index.tolist()):
            mask, chunk = self.dataset.id.read_direct_chunk((j, *rest))
            out.id.write_direct_chunk((i, *rest), chunk, mask)


def _put(group, name: str, value: ArrayOrLink, compression_level: int) -> None:
    import h5py

    if isinstance(value, (h5py.ExternalLink, h5py.SoftLink)):
        group[name] = value
        return
    if isinstance(value, StoredFrames):
        if len(value) and value.copyable(compression_level):
            value.copy_into(group, name, compression_level)
            return
        value = np.asarray(value)
    array = np.asarray(value)
    # An empty stack cannot be chunked one frame per chunk; it holds nothing to compress.
    if is_image(array) and array.shape[0] > 0:
        group.create_dataset(
            name,
            data=array,
            chunks=(1, *array.shape[1:]),
            compression="gzip",
            compression_opts=compression_level,
            shuffle=True,
            track_times=False,
        )
    else:
        # Small numeric arrays stay contiguous and uncompressed: checks read them whole.
        group.create_dataset(name, data=array, track_times=False)
