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


def is_image(array: np.ndarray) -> bool:
    """Whether an array is a stack of frames (colour uint8 or depth) that is stored compressed."""
    if array.dtype == np.uint8 and array.ndim == 4 and array.shape[-1] == 3:
        return True
    return array.dtype in (np.uint16, np.float32) and array.ndim == 3 and array.shape[1] >= 16 and array.shape[2] >= 16


def _put(group, name: str, value: ArrayOrLink, compression_level: int) -> None:
    import h5py

    if isinstance(value, (h5py.ExternalLink, h5py.SoftLink)):
        group[name] = value
        return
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
