"""The lock that guards an output against a second writer (``.OUT.lock`` beside it)."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import stat
import time
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from democli.errors import LockedError
from democli.version.files import PLACE_ERRNOS, write_error


def pid_alive(pid: object) -> bool:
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
            if e.errno not in PLACE_ERRNOS:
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
                    if e.errno in PLACE_ERRNOS:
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
            holder.get("host") != me["host"] or (holder.get("pid") != me["pid"] and pid_alive(holder.get("pid")))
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
