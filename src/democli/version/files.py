"""One file written durably: fsync of a file and of its folder, an atomic replace of one file,
and the run error (exit 2 with what to do) for an OSError met writing an output."""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path
from typing import Iterable, Union

from democli.errors import WriteError

PathLike = Union[str, "os.PathLike[str]"]
Data = Union[bytes, bytearray, Iterable[bytes]]  # a file's content, whole or in pieces

# The environment, not democli, is at fault: the user gets a message, not a traceback.
WRITE_ERRNOS = {
    errno.ENOSPC,
    errno.EDQUOT,
    errno.EACCES,
    errno.EPERM,
    errno.EROFS,
    errno.EFBIG,
    errno.EIO,
    errno.ENAMETOOLONG,
}
# Creating the lock beside OUT is the first write of every output: there these also mean the
# place cannot hold democli's files (-o /proc/x: ENOENT for a folder that exists).
PLACE_ERRNOS = WRITE_ERRNOS | {
    errno.ENOENT,
    errno.ENOTDIR,
    errno.EINVAL,
    errno.EOPNOTSUPP,
    errno.EMLINK,
    errno.ENXIO,
    errno.ENODEV,
}


def write_error(e: OSError, out: Path, where: PathLike | None = None) -> WriteError:
    """The run error for an OSError met writing the output ``out`` (at ``where``): exit 2 with
    what to do, never an "internal error" and never a finding about an episode."""
    out = Path(out)
    where = out if where is None else where
    if e.errno == errno.ENAMETOOLONG:
        return WriteError(
            f"cannot write {out}: the name is too long ({len(os.fsencode(out.name))} bytes; "
            "democli writes a lock and a temporary beside it that add up to 20)",
            hint="choose a shorter -o (a file name of at most 230 bytes)",
        )
    hint = {
        errno.ENOSPC: "free some space on that filesystem, or choose another -o",
        errno.EDQUOT: "your disk quota is used up; free some space, or choose another -o",
        errno.EROFS: "that filesystem is read-only; choose another -o",
        errno.EIO: "the device reported an input/output error; check it, or choose another -o",
    }.get(e.errno or 0, f"check the permissions of {out.parent}, or choose another -o")
    if e.errno not in WRITE_ERRNOS:
        hint = f"{out.parent} cannot hold democli's files; choose another -o"
    # os.strerror, not e.strerror: h5py puts its whole error stack (with our temporary
    # path and a timestamp) in strerror.
    return WriteError(f"cannot write {where}: {os.strerror(e.errno or 0)}", hint=hint)


def fsync_dir(path: PathLike) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as e:
        if e.errno != errno.EINVAL:  # some filesystems cannot sync a directory
            raise
    finally:
        os.close(fd)


def write_file(path: PathLike, data: Data) -> None:
    """Write bytes, or an iterable of bytes pieces, and fsync (never through a symbolic link)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o644)
    with os.fdopen(fd, "wb") as f:
        if isinstance(data, (bytes, bytearray)):
            f.write(data)
        else:
            for piece in data:
                f.write(piece)
        f.flush()
        os.fsync(f.fileno())


def tmp_write(path: PathLike, data: bytes) -> None:
    """Replace one file atomically; OSError propagates so the caller decides how much it cares."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
