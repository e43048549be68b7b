"""The dataset version folder (DESIGN §2): manifest, hashes, links, locks, atomic rename.

Everything that writes a version goes through VersionWriter, so a version at OUT is either
absent or complete, whatever happens to the process that writes it.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import itertools
import json
import os
import re
import shutil
import signal
import socket
import stat
import sys
import tempfile
import time
from pathlib import Path
from types import TracebackType
from typing import Any, Callable, Iterable, Iterator, Literal, Union

import xxhash

from democli.errors import InputError, LockedError, OutputExistsError, WriteError

PathLike = Union[str, "os.PathLike[str]"]
Data = Union[bytes, bytearray, Iterable[bytes]]  # a file's content, whole or in pieces

FORMAT_VERSION = 1
MANIFEST = "dataset.json"

_BLOCK = 1 << 20
_FICLONE = 0x40049409 if sys.platform.startswith("linux") else None
# Errors that mean "this filesystem cannot do that", so the next way of linking is tried;
# anything else (disk full, missing source) is a real failure and propagates.
_NO_REFLINK = {errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOTTY, errno.EINVAL, errno.EXDEV, errno.EPERM, errno.ENOSYS}
_NO_HARDLINK = {errno.EXDEV, errno.EPERM, errno.EMLINK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOSYS}
# The environment, not democli, is at fault: the user gets a message, not a traceback.
_WRITE_ERRNOS = {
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
_PLACE_ERRNOS = _WRITE_ERRNOS | {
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
    if e.errno not in _WRITE_ERRNOS:
        hint = f"{out.parent} cannot hold democli's files; choose another -o"
    # os.strerror, not e.strerror: h5py puts its whole error stack (with our temporary
    # path and a timestamp) in strerror.
    return WriteError(f"cannot write {where}: {os.strerror(e.errno or 0)}", hint=hint)


_NOT_SIDECARS = ("episodes", "sources")
_FORCE_HINT = "pass --force to replace it, or choose another -o"

# The crash-test hook (tests/test_crash.py, docs/security.md): DEMOCLI_KILL_AT="POINT:N" makes
# this process SIGKILL itself the N-th time it reaches POINT, so a test can stop a run at an exact
# step (after N results merged, N files linked, during the manifest write, between the renames)
# instead of racing a timer. DEMOCLI_STOP_AT="POINT:N" sends SIGSTOP instead: the run freezes there
# (holding whatever it holds, e.g. OUT's lock) until the test sends SIGCONT. Unset, each costs one
# environment lookup per point.
KILL_ENV = "DEMOCLI_KILL_AT"
STOP_ENV = "DEMOCLI_STOP_AT"
_reached: dict[tuple[str, str], int] = {}


def crash_point(name: str) -> None:
    for env, sig in ((KILL_ENV, signal.SIGKILL), (STOP_ENV, signal.SIGSTOP)):
        spec = os.environ.get(env)
        if not spec:
            continue
        point, _, n = spec.rpartition(":")
        if point != name:
            continue
        _reached[env, name] = _reached.get((env, name), 0) + 1
        if str(_reached[env, name]) == n:
            os.kill(os.getpid(), sig)


def canonical_json(obj: Any) -> bytes:
    return b"".join(canonical_json_chunks(obj))


def canonical_json_chunks(obj: Any, size: int = 1 << 16) -> Iterator[bytes]:
    """canonical_json's bytes in pieces of about ``size``: an indented dump is encoded in pure
    Python, one small string per token, and joining those for a manifest of 5,000 episodes
    costs several megabytes at once."""
    encoder = json.JSONEncoder(sort_keys=True, indent=2, ensure_ascii=False, allow_nan=False)
    pending, length = [], 0
    for piece in itertools.chain(encoder.iterencode(obj), ("\n",)):
        pending.append(piece)
        length += len(piece)
        if length >= size:
            yield "".join(pending).encode("utf-8")
            pending, length = [], 0
    if pending:
        yield "".join(pending).encode("utf-8")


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


def safe_relpath(s: str) -> str:
    # One spelling per file: "." components are refused too, so a path compares equal to itself.
    if not isinstance(s, str) or not s:
        raise InputError(f"invalid path in manifest: {s!r}")
    if "\x00" in s or "\\" in s or s.startswith("/"):
        raise InputError(f"unsafe path {s!r}: must be a relative POSIX path")
    if any(part in ("", ".", "..") for part in s.split("/")):
        raise InputError(f"unsafe path {s!r}: empty, '.' or '..' component")
    return s


def safe_id(s: Any) -> str:
    """s itself when it is an episode id safe as one file name (DESIGN §3): non-empty text of at
    most 255 bytes with no '/', '\\' or NUL, not '.' or '..'. Checked on every id read from a
    manifest before anything builds a path from it (clean writes ``episodes/ID.h5``)."""
    from democli.safepath import UnsafePath, check_component

    try:
        return check_component(s, what="episode id")
    except UnsafePath as e:
        raise InputError(f"unsafe {e.message}") from None


def _check_parent_path(s: Any) -> None:
    # The parent lives beside this version, so "../v3" is legitimate; only absolute paths
    # (which would tie the manifest to one machine) and unparsable ones are refused.
    if not isinstance(s, str) or not s or s.startswith("/") or "\x00" in s or "\\" in s:
        raise InputError(f"invalid parent path in manifest: {s!r}")


def _fsync_dir(path: PathLike) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as e:
        if e.errno != errno.EINVAL:  # some filesystems cannot sync a directory
            raise
    finally:
        os.close(fd)


def _write_file(path: PathLike, data: Data) -> None:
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
    _fsync_dir(path.parent)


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


_ENTRY_KEYS = {"id", "source", "hash", "frames", "bytes"}
_SOURCE_KEYS = {"path", "locator"}


def build_manifest(
    *,
    name: str,
    contract: dict[str, Any],
    parent: dict[str, str] | None,
    stage: dict[str, Any],
    sidecars: dict[str, str],
    episodes: list[dict[str, Any]],
) -> dict[str, Any]:
    eps, seen = [], set()
    for ep in episodes:
        if ep["id"] in seen:
            raise InputError(
                f"two episodes with id {ep['id']!r}", hint="episode ids must be unique within a version (DESIGN §3)"
            )
        seen.add(ep["id"])
        safe_id(ep["id"])
        src = ep["source"]
        safe_relpath(src["path"])
        # An entry already in the manifest's shape is kept, not copied: at 5,000 episodes each
        # copy is another megabyte or two of the driver's peak.
        if ep.keys() == _ENTRY_KEYS and src.keys() == _SOURCE_KEYS:
            eps.append(ep)
        else:
            eps.append(
                {
                    "id": ep["id"],
                    "source": {"path": src["path"], "locator": src.get("locator")},
                    "hash": ep["hash"],
                    "frames": ep["frames"],
                    "bytes": ep["bytes"],
                }
            )
    eps.sort(key=lambda e: e["id"])
    if parent is not None:
        _check_parent_path(parent["path"])
        parent = {"path": parent["path"], "sha256": parent["sha256"]}
    return {
        "format": FORMAT_VERSION,
        "name": name,
        "contract": {k: contract[k] for k in ("name", "version", "sha256")},
        "parent": parent,
        "stage": {k: stage[k] for k in ("command", "options", "democli")},
        "sidecars": {safe_relpath(k): v for k, v in sorted(sidecars.items())},
        "episodes": eps,
    }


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


def manifest_digest(manifest: dict[str, Any]) -> str:
    """The manifest's own checksum, over its canonical JSON without the ``digest`` field: verify
    recomputes it, so an edited ``frames`` count or hash in dataset.json is reported, not trusted."""
    body = {k: v for k, v in manifest.items() if k != "digest"}
    return "sha256:" + hashlib.sha256(canonical_json(body)).hexdigest()


def is_version(path: PathLike) -> bool:
    return Path(path).is_dir() and (Path(path) / MANIFEST).is_file()


MANIFEST_LIMIT = 1 << 30  # a million episodes' entries fit; /dev/zero does not


def read_manifest(version_dir: Path) -> dict[str, Any]:
    """The version's dataset.json, read only as the regular file it is (a FIFO, a device or a link
    out of the folder is refused: safepath.read_regular), checked for shape and safe paths."""
    from democli.safepath import read_regular

    path = Path(version_dir) / MANIFEST
    try:
        m = json.loads(read_regular(path, MANIFEST_LIMIT, what="democli manifest").decode("utf-8"))
    except FileNotFoundError:
        raise InputError(
            f"{path} not found: {version_dir} is not a democli version folder",
            hint="make one with: democli validate RAW -o OUT",
        ) from None
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT_VERSION:
        found = m.get("format") if isinstance(m, dict) else None
        raise InputError(
            f"{path}: format {found!r} is not supported (expected {FORMAT_VERSION})",
            hint="this version was written by another democli release",
        )
    try:
        _check_shape(m)
        for ep in m["episodes"]:
            safe_id(ep["id"])
            safe_relpath(ep["source"]["path"])
        for rel in m["sidecars"]:
            safe_relpath(rel)
        if m["parent"] is not None:
            _check_parent_path(m["parent"]["path"])
    except InputError as e:
        raise InputError(f"{path}: {e.message}") from None
    except (KeyError, TypeError) as e:
        raise InputError(f"{path}: malformed manifest ({e!r})") from None
    return m


def _check_shape(m: dict[str, Any]) -> None:
    """Every field a reader of the manifest indexes, with its type: whatever opens a version after
    read_manifest may then trust it (a hand-edited or damaged dataset.json is refused here)."""

    def need(ok: bool, where: str, what: str) -> None:
        if not ok:
            raise InputError(f"malformed manifest: {where} must be {what}")

    def is_int(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0

    need(isinstance(m.get("name"), str), "name", "a string")
    need(m.get("digest") is None or isinstance(m["digest"], str), "digest", "a string")
    need(isinstance(m.get("episodes"), list), "episodes", "a list")
    need(isinstance(m.get("sidecars"), dict), "sidecars", "an object")
    need(isinstance(m.get("stage"), dict), "stage", "an object")
    need(isinstance(m.get("contract"), dict), "contract", "an object")
    need("parent" in m and (m["parent"] is None or isinstance(m["parent"], dict)), "parent", "null or an object")
    if m["parent"] is not None:
        need(isinstance(m["parent"].get("sha256"), str), "parent.sha256", "a string")
    for rel, digest in m["sidecars"].items():
        need(isinstance(digest, str), f"sidecars[{rel!r}]", "a sha256 string")
    for i, ep in enumerate(m["episodes"]):
        where = f"episodes[{i}]"
        need(isinstance(ep, dict), where, "an object")
        need(isinstance(ep.get("id"), str) and ep["id"] != "", f"{where}.id", "a non-empty string")
        need(ep.get("hash") is None or isinstance(ep["hash"], str), f"{where}.hash", "a string or null")
        need("hash" in ep, f"{where}.hash", "present")
        need(is_int(ep.get("frames")), f"{where}.frames", "a whole number")
        need(is_int(ep.get("bytes")), f"{where}.bytes", "a whole number")
        src = ep.get("source")
        need(isinstance(src, dict) and isinstance(src.get("path"), str), f"{where}.source.path", "a string")
        need(
            src.get("locator") is None or isinstance(src["locator"], str), f"{where}.source.locator", "a string or null"
        )


# Stages that rewrite episodes (clean's repairs, trim, merge --map) write them into a scratch
# folder ``.OUT.KIND-PID`` beside OUT before the VersionWriter links them into the output.
SCRATCH_KINDS = ("clean", "trim", "merge")


def scratch_folder(out: Path, kind: str) -> Path:
    """A new, empty ``.OUT.KIND-PID`` beside OUT (KIND one of SCRATCH_KINDS): the caller removes
    it when done; ``clean_leftovers`` removes it once its writer is dead. A filesystem that
    cannot hold it is the run's WriteError (exit 2), like any other write of the output."""
    assert kind in SCRATCH_KINDS, kind
    absolute = Path(os.path.abspath(out))
    scratch = absolute.parent / f".{absolute.name}.{kind}-{os.getpid()}"
    try:
        absolute.parent.mkdir(parents=True, exist_ok=True)
        if os.path.islink(scratch) or (os.path.lexists(scratch) and not scratch.is_dir()):
            os.unlink(scratch)  # never write through, or refuse to run because of, a planted name
        shutil.rmtree(scratch, ignore_errors=True)
        os.mkdir(scratch)
    except OSError as e:
        raise write_error(e, Path(out)) from e
    return scratch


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


def clean_leftovers(out: Path) -> list[Path]:
    """Remove what dead writers of OUT left beside it; call it holding OUT's lock.

    ``.OUT.tmp-PID`` is a half-written output and ``.OUT.KIND-PID`` (``scratch_folder``) a stage's
    rewritten episodes (both removed); ``.OUT.old-PID`` with no OUT is a --force replace killed
    between its two renames (renamed back, so the old output survives)."""
    out = Path(os.path.abspath(out))
    kinds = "|".join(("tmp", "old", *SCRATCH_KINDS))
    pat = re.compile(rf"\.{re.escape(out.name)}\.({kinds})-(\d+)(\.[A-Za-z0-9]+)?")
    cleaned = []
    for p in sorted(out.parent.iterdir()):
        m = pat.fullmatch(p.name)
        if not m or (int(m[2]) != os.getpid() and _pid_alive(int(m[2]))):
            continue
        if m[1] in SCRATCH_KINDS and int(m[2]) == os.getpid():
            continue  # this run's own scratch: the stage is linking its rewritten episodes from it
        if m[1] == "old" and not os.path.lexists(out):
            os.rename(p, out)
        elif p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()  # a single file's temporary (atomic_file)
        cleaned.append(p)
    return cleaned


def _pid_alive(pid: object) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    try:  # a zombie answers signals but will never release anything
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except (OSError, IndexError):
        return True


# Forked workers inherit the lock's open file description, which would keep the flock held
# after the writer itself is killed; closing the child's copy leaves the parent's lock intact.
_held_locks: set[int] = set()


def _drop_inherited_locks() -> None:
    for fd in _held_locks:
        os.close(fd)
    _held_locks.clear()


os.register_at_fork(after_in_child=_drop_inherited_locks)


class OutputLock:
    """The lock that guards OUT against a second writer: ``.OUT.lock`` beside it.

    The lock file is created with O_EXCL and carries {"pid", "host"} for messages and for
    refusing a writer on another host, but the real guard is an flock on it. The kernel drops
    an flock when its holder dies (SIGKILL included), so taking over a stale lock is just
    acquiring the flock on the file that is still linked at the lock path: there is no rename
    or unlink by the newcomer, hence no moment where two processes both own it. A releaser
    unlinks the file while still holding the flock, and an acquirer that finds its inode no
    longer at the path starts again (it may have flocked the unlinked file while a third
    process created and locked a new one). Every writer of an output (versions, exports) takes
    this lock; held, it is not inherited by forked workers.
    """

    def __init__(self, out: Path, shown: Path | None = None):
        absolute = Path(os.path.abspath(out))
        self.path = absolute.parent / f".{absolute.name}.lock"
        self.shown = Path(out) if shown is None else shown
        self._fd: int | None = None

    def _locked(self, holder: dict[str, Any]) -> LockedError:
        return LockedError(
            f"{self.shown} is being written by another democli run "
            f"(pid {holder.get('pid', '?')} on {holder.get('host', '?')})",
            hint="wait for it to finish, or remove the lock file if that process is gone",
        )

    def _not_a_lock(self) -> LockedError:
        """Something democli did not make sits at the lock's name: never written through or
        read, never removed (it may be anything); the run stops naming it."""
        try:
            mode = os.lstat(self.path).st_mode
            what = (
                "a symbolic link"
                if stat.S_ISLNK(mode)
                else "a folder"
                if stat.S_ISDIR(mode)
                else "a FIFO"
                if stat.S_ISFIFO(mode)
                else "not a regular file"
            )
        except OSError:
            what = "not a regular file"
        return LockedError(
            f"{self.shown}: its lock file {self.path} is {what}, not a lock democli made; nothing was written",
            hint="remove it yourself if no democli run is writing there",
        )

    @staticmethod
    def _holder(fd: int) -> dict[str, Any]:
        try:
            h = json.loads(os.pread(fd, 4096, 0) or b"{}")
            return h if isinstance(h, dict) else {}
        except ValueError:
            return {}

    def _same_inode(self, fd: int) -> bool:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return False
        mine = os.fstat(fd)
        return (st.st_dev, st.st_ino) == (mine.st_dev, mine.st_ino)

    def acquire(self) -> None:
        try:
            self._acquire()
        except OSError as e:
            if e.errno not in _PLACE_ERRNOS:
                raise
            raise write_error(e, self.shown, self.path) from None

    def _acquire(self) -> None:
        me = {"pid": os.getpid(), "host": socket.gethostname()}
        for _ in range(100):
            created = True
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
            except FileExistsError:
                created = False
                try:
                    fd = os.open(self.path, os.O_RDWR | os.O_NOFOLLOW | os.O_NONBLOCK)
                except FileNotFoundError:
                    continue  # released between our two opens
                except OSError as e:  # a link (ELOOP) or a folder (EISDIR) planted at the lock's name
                    if e.errno in _PLACE_ERRNOS:
                        raise
                    raise self._not_a_lock() from None
            if not created and not stat.S_ISREG(os.fstat(fd).st_mode):  # a FIFO or a device planted there
                os.close(fd)
                raise self._not_a_lock()
            try:
                if self._own(fd, me):
                    self._fd = fd
                    _held_locks.add(fd)
                    return
            except BaseException:
                # A lock we created and could not write (disk full) is not left behind empty.
                if created and self._same_inode(fd):
                    with contextlib.suppress(OSError):
                        os.unlink(self.path)
                os.close(fd)
                raise
            os.close(fd)
        raise LockedError(
            f"{self.shown}: could not take the lock {self.path}",
            hint="another democli run keeps taking and releasing it; retry",
        )

    def _own(self, fd: int, me: dict[str, Any]) -> bool:
        """True once fd is the lock; False if the file was released under us (try again)."""
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._holder(fd)
            for _ in range(20):  # a new holder writes its name just after taking the flock
                if holder:
                    break
                time.sleep(0.05)
                holder = self._holder(fd)
            raise self._locked(holder) from None
        if not self._same_inode(fd):
            return False
        holder = self._holder(fd)
        # The flock is free, so an empty holder is a creator killed before it wrote, or one
        # that lost the flock race to us. The pid check is what refuses a writer that does not
        # hold an flock (another host's view of a network filesystem, a hand-made lock).
        if holder and (
            holder.get("host") != me["host"] or (holder.get("pid") != me["pid"] and _pid_alive(holder.get("pid")))
        ):
            raise self._locked(holder)
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(me).encode(), 0)
        os.fsync(fd)
        return True

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        _held_locks.discard(fd)
        try:
            if self._same_inode(fd):
                os.unlink(self.path)
        finally:
            os.close(fd)

    def __enter__(self) -> "OutputLock":
        self.acquire()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> Literal[False]:
        self.release()
        return False


@contextlib.contextmanager
def atomic_file(path: Path, *, force: bool = True) -> Iterator[Path]:
    """Yield a new temporary path beside ``path`` (created O_EXCL, never through a link) to write
    the whole file into; on success it is fsynced and renamed over ``path`` under path's lock,
    so a reader never sees half a file; on any error it is removed. ``force=False``: an existing
    ``path`` is refused."""
    path = Path(path)
    absolute = Path(os.path.abspath(path))
    try:
        with _atomic_file(path, absolute, force) as tmp:
            yield tmp
    except OSError as e:
        if e.errno not in _WRITE_ERRNOS:
            raise
        raise write_error(e, path) from e


@contextlib.contextmanager
def _atomic_file(path: Path, absolute: Path, force: bool) -> Iterator[Path]:
    absolute.parent.mkdir(parents=True, exist_ok=True)
    with OutputLock(absolute, shown=path):
        if not force and os.path.lexists(absolute):
            raise OutputExistsError(f"{path} already exists", hint="pass --force to replace it")
        if absolute.is_dir() and not absolute.is_symlink():  # --force replaces a file, never a folder
            raise OutputExistsError(
                f"{path} is a folder, not a file", hint="remove it yourself, or choose another name"
            )
        clean_leftovers(absolute)
        tmp = absolute.parent / f".{absolute.name}.tmp-{os.getpid()}{absolute.suffix}"
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644))
        try:
            yield tmp
            fd = os.open(tmp, os.O_RDONLY | os.O_NOFOLLOW)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            crash_point("rename")
            os.replace(tmp, absolute)
            crash_point("committed")
            _fsync_dir(absolute.parent)
        finally:
            if os.path.lexists(tmp):
                os.unlink(tmp)


def write_file_atomically(path: Path, data: bytes | str, *, force: bool = True) -> None:
    """Replace one file (a report, a rendered page) atomically: atomic_file with its content."""
    with atomic_file(path, force=force) as tmp:
        _write_file(tmp, data.encode("utf-8") if isinstance(data, str) else data)


class AtomicFolder:
    """A folder written into ``.OUT.tmp-PID`` beside OUT and renamed into place on commit: the
    one atomic output under every writer (versions, exports, annotation projects).

    From enter to exit it holds OUT's ``OutputLock``; it removes the leftovers of a run that was
    killed (rolling back one killed between its renames) before it looks at OUT; an existing OUT
    is replaced only with ``force`` and only when ``replaceable(OUT)`` says democli wrote it (so
    ``--force -o .`` never wipes a folder of the user's). Commit fsyncs every file and folder,
    renames the old OUT aside, the new one into place (renaming the old back if that fails),
    and only then removes the old one. Nothing is left behind on any error.
    """

    kind = "folder"  # named in the refusal of an OUT that democli did not write

    def __init__(
        self,
        out: Path,
        *,
        force: bool = False,
        replaceable: Callable[[Path], bool] | None = None,
        kind: str | None = None,
    ):
        if kind is not None:
            self.kind = kind
        self.out = Path(out)
        self.force = force
        self._abs = Path(os.path.abspath(out))
        self._replaceable = replaceable or is_version
        self._lock = OutputLock(self._abs, shown=self.out)
        self.lock_path = self._lock.path
        self.root = self._abs.parent / f".{self._abs.name}.tmp-{os.getpid()}"
        self.cleaned: list[Path] = []
        self._sidecars: set[str] = set()
        self._state = "new"

    # -- lifecycle -----------------------------------------------------------------------
    def __enter__(self) -> AtomicFolder:
        # Named at enter, not construction: a writer built before a fork belongs to the child.
        self.root = self._abs.parent / f".{self._abs.name}.tmp-{os.getpid()}"
        with self._guard():
            try:
                self._abs.parent.mkdir(parents=True, exist_ok=True)
                self._lock.acquire()
                self.cleaned += clean_leftovers(self._abs)
                if os.path.lexists(self._abs):
                    if not self.force:
                        raise OutputExistsError(f"{self.out} already exists", hint=_FORCE_HINT)
                    if not (self._replaceable(self._abs) or (self._abs.is_dir() and not any(self._abs.iterdir()))):
                        raise OutputExistsError(
                            f"{self.out} exists and is not a democli {self.kind}",
                            hint="remove it yourself, or choose another -o",
                        )
                self.root.mkdir()
            except BaseException:
                self._lock.release()
                raise
        self._state = "open"
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> Literal[False]:
        try:
            if self._state != "committed":
                shutil.rmtree(self.root, ignore_errors=True)
        finally:
            self._lock.release()
        if isinstance(exc, OSError) and exc.errno in _WRITE_ERRNOS:
            raise self._write_error(exc) from exc  # e.g. from an HDF5 writer given path()
        if exc is None and self._state != "committed":
            raise RuntimeError(f"{type(self).__name__} for {self.out} exited without commit(); nothing was written")
        return False

    # -- writing ---------------------------------------------------------------------------
    def _write_error(self, e: OSError, path: PathLike | None = None) -> WriteError:
        where = path if path is not None else (e.filename or self.out)
        try:  # name the place the user asked for, not our temporary folder
            where = self.out / Path(where).relative_to(self.root)
        except (ValueError, TypeError):
            pass
        return write_error(e, self.out, where)

    @contextlib.contextmanager
    def _guard(self, path: PathLike | None = None) -> Iterator[None]:
        try:
            yield
        except OSError as e:
            if e.errno not in _WRITE_ERRNOS:
                raise
            raise self._write_error(e, path) from e

    def path(self, relpath: str) -> Path:
        if self._state != "open":
            raise RuntimeError(f"{type(self).__name__} is not open")
        p = self.root / safe_relpath(relpath)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def record_sidecar(self, relpath: str) -> None:
        rel = safe_relpath(relpath)
        if rel != MANIFEST and rel.split("/")[0] not in _NOT_SIDECARS:
            self._sidecars.add(rel)

    def write_bytes(self, relpath: str, data: Data) -> None:
        """Write ``data`` (bytes, or an iterable of bytes pieces) at relpath inside the version."""
        p = self.path(relpath)
        with self._guard(p):
            _write_file(p, data)
        self.record_sidecar(relpath)
        crash_point("manifest" if relpath == MANIFEST else "sidecar")

    def write_json(self, relpath: str, obj: Any) -> None:
        self.write_bytes(relpath, canonical_json_chunks(obj))

    def write_document(self, relpath: str, data: Any) -> None:
        """A text file, or JSON indented for people (an export's card, maps, tasks)."""
        text = data if isinstance(data, str) else json.dumps(data, indent=2, sort_keys=True) + "\n"
        self.write_bytes(relpath, text.encode("utf-8"))

    def write_text(self, relpath: str, text: str) -> None:
        self.write_bytes(relpath, text.encode("utf-8"))

    def add_episode_file(self, src: Path, relpath: str) -> str:
        if safe_relpath(relpath).split("/")[0] not in _NOT_SIDECARS:
            raise ValueError(f"episode files go under episodes/ or sources/, not {relpath!r}")
        dst = self.path(relpath)
        with self._guard(dst):
            how = bring_in(src, dst)
        crash_point("link")
        return how

    def _fsync_tree(self) -> None:
        for d, _dirs, files in os.walk(self.root):
            for f in files:
                p = os.path.join(d, f)
                st = os.lstat(p)
                # Hard links (nlink > 1) share the parent's already-durable data; only their
                # directory entries are new, and the directory fsync below covers those.
                if stat.S_ISREG(st.st_mode) and st.st_nlink == 1:
                    fd = os.open(p, os.O_RDONLY)
                    try:
                        os.fsync(fd)
                    finally:
                        os.close(fd)
            _fsync_dir(d)

    def commit(self) -> None:
        """fsync the folder and rename it into place (the old OUT renamed back if that fails)."""
        if self._state != "open":
            raise RuntimeError(f"{type(self).__name__} is not open")
        if self.kind == "export":  # the folders people train on carry their own files' hashes
            with self._guard():
                _write_file(self.root / EXPORT_CHECKSUMS, canonical_json(folder_checksums(self.root)))
        self._fsync_tree()
        old = None
        if os.path.lexists(self._abs):
            if not self.force:  # appeared while we were writing
                raise OutputExistsError(f"{self.out} already exists", hint=_FORCE_HINT)
            old = self._abs.parent / f".{self._abs.name}.old-{os.getpid()}"
            os.rename(self._abs, old)
            crash_point("replace")
        crash_point("rename")
        try:
            os.rename(self.root, self._abs)
        except BaseException:
            if old is not None:
                os.rename(old, self._abs)
            raise
        self._state = "committed"
        crash_point("committed")
        _fsync_dir(self._abs.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


class VersionWriter(AtomicFolder):
    """Write one version (DESIGN §1) atomically: an AtomicFolder whose commit writes the
    manifest, with every sidecar's sha256, last."""

    kind = "version"

    def __init__(self, out: Path, *, force: bool = False):
        super().__init__(out, force=force, replaceable=is_version)

    def __enter__(self) -> "VersionWriter":
        super().__enter__()
        return self

    def _discover_sidecars(self, episode_sources: set[str]) -> None:
        # Every file of the version is either an episode's source (hashed in its episode
        # entry) or a sidecar with a sha256: a file made through path() and never recorded,
        # or a reader's metadata carried under sources/ (info.json, features.json), is still
        # covered, so verify can tell a changed or stray file from a listed one.
        for d, _dirs, files in os.walk(self.root):
            rel_d = os.path.relpath(d, self.root)
            for f in files:
                rel = f if rel_d == "." else f"{rel_d}/{f}"
                if rel != MANIFEST and rel not in episode_sources and os.path.isfile(os.path.join(d, f)):
                    self._sidecars.add(rel)

    def commit(self, manifest_without_sidecars: dict[str, Any]) -> None:  # type: ignore[override]
        if self._state != "open":
            raise RuntimeError("VersionWriter is not open")
        manifest = dict(manifest_without_sidecars)
        for ep in manifest.get("episodes", []):
            if not os.path.lexists(self.root / safe_relpath(ep["source"]["path"])):
                raise ValueError(f"episode {ep['id']!r}: {ep['source']['path']} is not in the version")
        # A multi-episode source (a robomimic file, LeRobot parquet, RLDS shard) is hashed whole as
        # a sidecar too: its episodes' content hashes cannot be re-checked without its reader.
        self._discover_sidecars(
            {ep["source"]["path"] for ep in manifest.get("episodes", []) if ep["source"].get("locator") is None}
        )
        manifest["sidecars"] = {rel: sha256_file(self.root / rel) for rel in sorted(self._sidecars)}
        manifest.pop("digest", None)
        manifest["digest"] = manifest_digest(manifest)
        self.write_json(MANIFEST, manifest)
        super().commit()
