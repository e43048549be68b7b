"""The atomic outputs: AtomicFolder (a folder renamed into place on commit), VersionWriter (a
version, its manifest written last), atomic_file (one file), the scratch folders of the stages that
rewrite episodes, and the cleaning of what killed writers left beside OUT."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import stat
from pathlib import Path
from types import TracebackType
from typing import Any, Callable, Iterator, Literal

from democli.errors import OutputExistsError, WriteError
from democli.version.crash import crash_point
from democli.version.files import WRITE_ERRNOS, Data, PathLike, fsync_dir, write_error, write_file
from democli.version.links import EXPORT_CHECKSUMS, bring_in, folder_checksums, sha256_file
from democli.version.lock import OutputLock, pid_alive
from democli.version.manifest import (
    MANIFEST,
    canonical_json,
    canonical_json_chunks,
    is_version,
    manifest_digest,
    safe_relpath,
)

_NOT_SIDECARS = ("episodes", "sources")
_FORCE_HINT = "pass --force to replace it, or choose another -o"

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
        if not m or (int(m[2]) != os.getpid() and pid_alive(int(m[2]))):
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
        if e.errno not in WRITE_ERRNOS:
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
            fsync_dir(absolute.parent)
        finally:
            if os.path.lexists(tmp):
                os.unlink(tmp)


def write_file_atomically(path: Path, data: bytes | str, *, force: bool = True) -> None:
    """Replace one file (a report, a rendered page) atomically: atomic_file with its content."""
    with atomic_file(path, force=force) as tmp:
        write_file(tmp, data.encode("utf-8") if isinstance(data, str) else data)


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
        if isinstance(exc, OSError) and exc.errno in WRITE_ERRNOS:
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
            if e.errno not in WRITE_ERRNOS:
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
            write_file(p, data)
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
            fsync_dir(d)

    def commit(self) -> None:
        """fsync the folder and rename it into place (the old OUT renamed back if that fails)."""
        if self._state != "open":
            raise RuntimeError(f"{type(self).__name__} is not open")
        if self.kind == "export":  # the folders people train on carry their own files' hashes
            with self._guard():
                write_file(self.root / EXPORT_CHECKSUMS, canonical_json(folder_checksums(self.root)))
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
        fsync_dir(self._abs.parent)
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
