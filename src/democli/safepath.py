"""The one path-safety module: every read of a user-named or metadata-named file, and every
path built from metadata, goes through here (docs/security.md).

- ``open_regular`` opens a file only when it is a regular file: ``lstat`` first, then an
  ``O_NOFOLLOW | O_NONBLOCK`` open and an ``fstat`` of the descriptor actually opened. A FIFO,
  a device (``/dev/zero``), a socket or a folder is refused without blocking and without
  reading a byte; a symbolic link is refused unless the caller follows links, and then the
  link's final target must be a regular file itself.
- ``read_regular`` reads such a file under a byte limit enforced on the bytes actually read
  (at most limit + 1 are read), never on what ``stat`` says.
- ``h5_source`` is the name h5py opens for an episode file: the descriptor checked above
  (``/proc/self/fd/N`` on Linux), so what HDF5 opens is the file that was checked.
- ``safe_join`` builds a path from metadata parts and refuses absolute parts, ``..``
  escapes and results whose real path leaves the root.
- ``check_component`` refuses a metadata name used as one path component that holds a
  separator, NUL, or is '.' or '..'.
- ``check_template`` refuses a path template with fields outside an allowed set or with a
  width, fill or precision over a small bound.
"""

from __future__ import annotations

import errno
import os
import stat
import string
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from democli.errors import InputError

MAX_TEMPLATE_WIDTH = 32  # {episode_index:06d} needs 6; anything past this is an attack
MAX_TEMPLATE_LENGTH = 1024


class NotRegularFile(InputError):
    """A file democli was asked to read is not a regular file (FIFO, device, socket, folder,
    a link not followed), or is larger than the limit for what it holds."""


class FileTooLarge(InputError):
    """A file democli was asked to read holds more bytes than the limit for what it is."""


class UnsafePath(InputError):
    """A path built from metadata would leave the folder it must stay inside."""


def _kind(mode: int) -> str:
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    return "not a regular file"


def _refuse(path, what: str) -> NotRegularFile:
    return NotRegularFile(
        f"{path}: {what}, not a regular file; democli reads only regular files", hint="replace it with the file itself"
    )


def open_regular(path: str | os.PathLike, *, follow_symlinks: bool = False) -> int:
    """A read-only descriptor of the regular file at path, or NotRegularFile / OSError.

    With ``follow_symlinks`` a link is resolved first and its final target must be a regular
    file; without it a link is refused. Opening never blocks (O_NONBLOCK, so a FIFO with no
    writer cannot hang) and the kind is checked again on the descriptor itself (fstat), so a
    file swapped between the checks is refused too."""
    shown = os.fspath(path)
    target = os.path.realpath(shown) if follow_symlinks else shown
    st = os.lstat(target)
    if not stat.S_ISREG(st.st_mode):
        raise _refuse(shown, f"a link to {_kind(st.st_mode)}" if os.path.islink(shown) else _kind(st.st_mode))
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(target, flags)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise _refuse(shown, "a symbolic link") from None
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise _refuse(shown, _kind(st.st_mode))
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd


def read_regular(path: str | os.PathLike, limit: int, *, follow_symlinks: bool = False, what: str = "file") -> bytes:
    """The bytes of the regular file at path, at most ``limit``: reads limit + 1 bytes at most
    and refuses the file when they arrive (a file growing while read, or lying in stat)."""
    fd = open_regular(path, follow_symlinks=follow_symlinks)
    try:
        chunks: list[bytes] = []
        got = 0
        while got <= limit:
            chunk = os.read(fd, min(1 << 20, limit + 1 - got))
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
    finally:
        os.close(fd)
    if got > limit:
        raise FileTooLarge(f"{os.fspath(path)}: over {limit} bytes; a {what} is at most {limit}")
    return b"".join(chunks)


def read_named_text(path: str | os.PathLike, limit: int, *, option: str, hint: str) -> str:
    """The text of a file the user named with ``option`` (an id list, a --map file): a regular
    file (a link is followed: the user named it), at most ``limit`` bytes, UTF-8. Anything else
    is a UsageError naming the option and the file, at once: a FIFO or /dev/zero is never read."""
    from democli.errors import UsageError

    shown = f"{option} {os.fspath(path)}"
    try:
        return read_regular(path, limit, follow_symlinks=True, what=f"{option} file").decode("utf-8")
    except FileTooLarge:
        raise UsageError(f"{shown}: over {limit} bytes; a {option} file is at most {limit}", hint=hint) from None
    except NotRegularFile as exc:
        raise UsageError(f"{shown} cannot be read: {exc.message.split(': ', 1)[-1]}", hint=hint) from None
    except UnicodeDecodeError as exc:
        raise UsageError(f"{shown} is not UTF-8 text (byte {exc.start})", hint=hint) from None
    except OSError as exc:
        raise UsageError(f"{shown} cannot be read: {exc.strerror or exc}", hint=hint) from None


def read_inside(root: str | os.PathLike, rel: str, limit: int, *, what: str) -> bytes:
    """The bytes of ``root/rel``, a file democli itself wrote inside a folder (a version's sidecar):
    it must lie inside root (no ``..``, no folder on the way that leads out) and be a regular file
    itself, never a link (democli writes sidecars as files) nor a FIFO or device. InputError
    (exit 2) naming it otherwise; at most ``limit`` bytes."""
    path = safe_join(root, *rel.split("/"), what=f"{os.fspath(root)}: {what}")
    return read_regular(path, limit, follow_symlinks=False, what=what)


@contextmanager
def h5_source(path: str | os.PathLike) -> Iterator[str]:
    """The name to hand h5py.File for the episode file at path, valid inside the with block.

    The file is opened with ``open_regular`` (links followed: which links may be followed is
    decided when the input is listed, F108); on Linux the name is ``/proc/self/fd/N`` of that
    descriptor, so HDF5 opens exactly the regular file that was checked."""
    fd = open_regular(path, follow_symlinks=True)
    try:
        proc = f"/proc/self/fd/{fd}"
        yield proc if os.path.exists(proc) else os.fspath(path)
    finally:
        os.close(fd)


def h5_open(h5py, path: str | os.PathLike):
    """h5py.File(path, "r") on a file checked by ``open_regular``: the one way an episode's
    HDF5 file is opened for reading."""
    with h5_source(path) as name:
        return h5py.File(name, "r")


def is_inside(root: str | os.PathLike, path: str | os.PathLike) -> bool:
    """Whether path's real path is root's real path or below it."""
    real_root = os.path.realpath(root)
    real = os.path.realpath(path)
    return real == real_root or real.startswith(real_root.rstrip(os.sep) + os.sep)


def walk_files(root: str | os.PathLike, top: str | os.PathLike | None = None) -> tuple[list[str], list[str]]:
    """The files below ``top`` (default: root) as paths relative to root, sorted, names starting
    with '.' left out; and, apart, every entry that is a symbolic link leading outside root (to a
    file or a folder): the one listing every reader uses, so a link out of the input is never
    read, hashed or carried, whatever the format (F108, docs/security.md). Folders are never
    entered through a link; a link that stays inside root is listed like the file it names."""
    root = Path(root)
    files: list[str] = []
    outside: list[str] = []
    start = Path(top) if top is not None else root
    if not start.is_dir() or not is_inside(root, start):
        return files, outside
    for dirpath, dirnames, filenames in os.walk(start, followlinks=False):
        here = Path(dirpath)
        keep = []
        for d in sorted(dirnames):
            if d.startswith("."):
                continue
            if os.path.islink(here / d) and not is_inside(root, here / d):
                outside.append((here / d).relative_to(root).as_posix())
            else:
                keep.append(d)  # a link inside root is not entered: what it names is walked itself
        dirnames[:] = [d for d in keep if not os.path.islink(here / d)]
        for name in sorted(filenames):
            if name.startswith("."):
                continue
            full = here / name
            rel = full.relative_to(root).as_posix()
            (outside if os.path.islink(full) and not is_inside(root, full) else files).append(rel)
    return sorted(files), sorted(outside)


def leads_out(root: str | os.PathLike, rel: str) -> bool:
    """Whether root/rel, links resolved at every level, is outside root."""
    return not is_inside(root, Path(root) / rel)


def safe_join(root: str | os.PathLike, *parts: str, what: str = "path") -> Path:
    """root / parts, refused (UnsafePath) when a part is empty, absolute, holds a NUL or a
    ``..`` component, or when the result's real path (links resolved) is outside root."""
    rel: list[str] = []
    for part in parts:
        if not isinstance(part, str) or not part or "\x00" in part:
            raise UnsafePath(
                f"{what} {part!r}: not a relative path", hint="metadata paths are relative to the dataset folder"
            )
        if part.startswith(("/", "\\")) or os.path.isabs(part) or (len(part) > 1 and part[1] == ":"):
            raise UnsafePath(f"{what} {part!r}: an absolute path; it must stay inside {root}")
        pieces = part.replace("\\", "/").split("/")
        if ".." in pieces:
            raise UnsafePath(f"{what} {part!r}: '..' leads out of {root}")
        rel.extend(p for p in pieces if p not in ("", "."))
    out = Path(root).joinpath(*rel)
    if not is_inside(root, out):
        raise UnsafePath(f"{what} {'/'.join(parts)!r}: leads out of {root} through a symbolic link")
    return out


def check_component(name: str, *, what: str = "name") -> str:
    """name itself when it can be one component of a file name built from metadata (an RLDS
    dataset ``name``, a LeRobot video feature key): non-empty text of at most 255 bytes with
    no '/', '\\' or NUL, not '.' or '..'; UnsafePath otherwise."""
    if not isinstance(name, str) or not name:
        raise UnsafePath(f"{what} {name!r:.60}: not a non-empty name")
    if any(c in name for c in ("/", "\\", "\x00")) or name in (".", "..") or len(name.encode("utf-8", "replace")) > 255:
        raise UnsafePath(
            f"{what} {name!r:.60}: not a plain name (no '/', '\\', NUL, '.' or '..', at most "
            "255 bytes); it would build a path outside the dataset folder"
        )
    return name


def check_template(
    template: str, allowed: Iterable[str], *, what: str = "path template", max_width: int = MAX_TEMPLATE_WIDTH
) -> str:
    """template itself when it is a str.format template naming only ``allowed`` fields, with
    no attribute or index access, no conversion, no nested fields, and a format spec of fill,
    align, sign, zero, width up to ``max_width`` and a type letter (no precision); UnsafePath
    otherwise."""
    allowed = set(allowed)
    if not isinstance(template, str):
        raise UnsafePath(f"{what} is {type(template).__name__}, not text")
    if len(template) > MAX_TEMPLATE_LENGTH:
        raise UnsafePath(f"{what} is {len(template)} characters long; at most {MAX_TEMPLATE_LENGTH}")
    try:
        parsed = list(string.Formatter().parse(template))
    except ValueError as exc:
        raise UnsafePath(f"{what} {template[:80]!r}: {exc}") from None
    for _literal, name, spec, conversion in parsed:
        if name is None:
            continue
        if name not in allowed:
            raise UnsafePath(
                f"{what} {template[:80]!r}: field {{{name[:40]}}} is not one of {', '.join(sorted(allowed))}"
            )
        if conversion:
            raise UnsafePath(f"{what} {template[:80]!r}: conversion !{conversion} is not allowed")
        if spec and not _small_spec(spec, max_width):
            raise UnsafePath(
                f"{what} {template[:80]!r}: format {{{name}:{spec[:40]}}} is not allowed "
                f"(at most a width of {max_width}, no precision)"
            )
    return template


def _small_spec(spec: str, max_width: int) -> bool:
    import re

    m = re.fullmatch(
        r"(?:(?P<fill>[^{}])?(?P<align>[<>=^]))?(?P<sign>[+\- ]?)(?P<zero>0?)"
        r"(?P<width>\d{0,3})(?P<type>[dxXob]?)",
        spec,
    )
    if m is None:
        return False
    return not m.group("width") or int(m.group("width")) <= max_width
