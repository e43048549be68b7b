"""The files of a version: content hashes, episode files brought in (reflink, hard link or a
relative reference), an export's checksums, and sidecars read back as democli wrote them."""

from __future__ import annotations

import errno
import fcntl
import hashlib
import os
import stat
import sys
from pathlib import Path
from typing import Any

import xxhash

from democli.errors import InputError
from democli.version.files import PathLike
from democli.version.manifest import FORMAT_VERSION, safe_relpath

_BLOCK = 1 << 20
_FICLONE = 0x40049409 if sys.platform.startswith("linux") else None
# Errors that mean "this filesystem cannot do that", so the next way of linking is tried;
# anything else (disk full, missing source) is a real failure and propagates.
_NO_REFLINK = {errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOTTY, errno.EINVAL, errno.EXDEV, errno.EPERM, errno.ENOSYS}
_NO_HARDLINK = {errno.EXDEV, errno.EPERM, errno.EMLINK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOSYS}


def _stream(path: PathLike, h: Any) -> None:
    # A reused buffer: reading into fresh bytes objects costs more than hashing them.
    buf = bytearray(_BLOCK)
    view = memoryview(buf)
    from democli.safepath import open_regular

    # Regular files only: a FIFO named like an episode would block the hash for ever.
    with os.fdopen(open_regular(path, follow_symlinks=True), "rb", buffering=0) as f:
        while n := f.readinto(buf):
            h.update(view[:n])


def sha256_file(path: PathLike) -> str:
    h = hashlib.sha256()
    _stream(path, h)
    return h.hexdigest()


def file_hash(path: PathLike) -> str:
    h = xxhash.xxh3_128()
    _stream(path, h)
    return f"xxh3_128:{h.hexdigest()}"


def _reflink(src: Path, dst: Path) -> None:
    if _FICLONE is None:
        raise OSError(errno.EOPNOTSUPP, "reflink is only tried on Linux")
    s = os.open(src, os.O_RDONLY)
    try:
        d = os.open(dst, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
        try:
            fcntl.ioctl(d, _FICLONE, s)
            os.fsync(d)
        except BaseException:
            os.close(d)
            os.unlink(dst)
            raise
        os.close(d)
    finally:
        os.close(s)


def bring_in(src: Path, dst: Path) -> str:
    src, dst = Path(src), Path(dst)
    if not stat.S_ISREG(os.stat(src).st_mode):  # fails early on a missing src: no dangling link
        raise InputError(f"{src} is not a regular file")
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        _reflink(src, dst)
        return "reflink"
    except OSError as e:
        if e.errno not in _NO_REFLINK:
            raise
    try:
        os.link(src, dst)
        return "hardlink"
    except OSError as e:
        if e.errno not in _NO_HARDLINK:
            raise
    # Point at the real file, not at the parent's own reference, so chains stay one hop;
    # both sides resolved so the relative path is computed in one namespace.
    real = os.path.realpath(src)
    os.symlink(os.path.relpath(real, os.path.realpath(dst.parent)), dst)
    return "reference"


EXPORT_CHECKSUMS = "checksums.json"  # an export's own manifest: every file's content hash


def folder_checksums(root: Path) -> dict[str, Any]:
    """{"format": 1, "files": {relpath: xxh3_128 hash}} of every regular file below root but the
    checksums file itself (links are listed by their target text): ``democli verify EXPORT``
    re-hashes them."""
    files: dict[str, str] = {}
    for d, dirs, names in os.walk(root):
        dirs.sort()
        rel_d = os.path.relpath(d, root)
        for name in sorted(names):
            rel = name if rel_d == "." else f"{rel_d}/{name}"
            p = os.path.join(d, name)
            if rel == EXPORT_CHECKSUMS:
                continue
            if os.path.islink(p):
                files[rel] = "link:" + os.readlink(p)
            elif os.path.isfile(p):
                files[rel] = file_hash(p)
    return {"format": FORMAT_VERSION, "files": files}


SIDECAR_LIMIT = 1 << 30  # the largest sidecar democli reads back (quality.json of a million episodes is ~0.5 GB)


def read_sidecar(root: Path, rel: str) -> bytes:
    """A sidecar of the version at root (splits.json, stats.json, a report) as democli wrote it: a
    regular file inside the version, never a link (it would read a file outside the dataset, and
    carry it into the next version), a FIFO or a device (exit 2 naming it: safepath.read_inside)."""
    from democli.safepath import read_inside

    return read_inside(root, safe_relpath(rel), SIDECAR_LIMIT, what="sidecar")


def has_sidecar(root: Path, rel: str) -> bool:
    """Whether anything is at a sidecar's name: a FIFO or a link there is read_sidecar's refusal,
    not "no such sidecar"."""
    return os.path.lexists(Path(root) / rel)
