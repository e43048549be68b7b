"""What every executor shares: the limits it enforces, the failures it reports, its shape.

An executor maps a module-level function over work items and knows nothing of what the
items are; the pipeline turns each Failure into a finding for that item.
"""

from __future__ import annotations

import errno
import os
import re
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator, Protocol, Sequence

from democli.errors import DemocliError, UsageError, WriteError


@dataclass(frozen=True)
class Limits:
    memory_mb: int | None = 4096  # address-space limit per worker process (RLIMIT_AS); None = unlimited
    timeout_s: float | None = 600.0  # wall time per item; None = unlimited

    def __post_init__(self) -> None:
        # Limits come straight from command-line options, so a bad one is a usage error.
        if self.memory_mb is not None and self.memory_mb <= 0:
            raise UsageError(f"memory limit must be a positive number of MB, got {self.memory_mb}")
        if self.timeout_s is not None and self.timeout_s <= 0:
            raise UsageError(f"timeout must be a positive number of seconds, got {self.timeout_s}")


@dataclass(frozen=True)
class Failure:
    kind: str  # "crash" | "timeout" | "memory" | "error" | "environment"
    message: str  # one line a user can read
    hint: str | None = None  # "environment": what the user can do about it


class WorkerStartError(DemocliError):
    """A worker could not load the function or context it was given, so no item can run."""


class Executor(Protocol):
    workers: int

    def map(
        self, fn: Callable[[Any, Any], Any], items: Sequence[Any], context: Any = None
    ) -> Iterator[tuple[int, Any]]:
        """Yield (index, fn(context, item) or Failure) as results arrive, each index once."""
        ...

    def close(self) -> None: ...

    # Executors that subclass this protocol inherit these, so every one is a context manager.
    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def describe_exception(exc: BaseException) -> str:
    text = " ".join(line.strip() for line in str(exc).splitlines() if line.strip())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# Errors only a write can give: wherever a worker meets one, the output's filesystem is at fault.
_WRITE_ONLY = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG}
# These can come from reading an input too (then they are about that episode, F106): they are
# the environment's only when the file named is inside democli's own output (.OUT.tmp-PID,
# .OUT.clean-PID, .OUT.trim-PID, .OUT.merge-PID).
_ON_OUTPUT = _WRITE_ONLY | {errno.EIO, errno.EACCES, errno.EPERM}
_OUTPUT_SIDE = re.compile(r"(?P<dir>.*?)/?\.(?P<name>[^/]+?)\.(?:tmp|clean|trim|merge)-\d+(?:[/.]|$)")
_HINTS = {
    errno.ENOSPC: "free some space on that filesystem, or choose another -o",
    errno.EDQUOT: "your disk quota is used up; free some space, or choose another -o",
    errno.EROFS: "that filesystem is read-only; choose another -o",
    errno.EIO: "the device reported an input/output error; check it, or choose another -o",
}


def item_failure(exc: BaseException) -> Failure:
    """The Failure of an item whose function raised ``exc``: "environment" when it is the output's
    filesystem failing a write (disk full, quota, read-only, an I/O error on the output), which
    the executor turns into a run error (exit 2, nothing written), never a finding about the
    episode; "error" otherwise. h5py reports the C library's errno and file only in its text."""
    text = str(exc)
    err = exc.errno if isinstance(exc, OSError) else None
    if not isinstance(err, int) or err not in _ON_OUTPUT:
        m = re.search(r"errno = (\d+)", text)
        err = int(m[1]) if m else err
    filename = getattr(exc, "filename", None)
    if not filename:
        m = re.search(r"filename = '([^']*)'", text)
        filename = m[1] if m else None
    out = None
    if isinstance(filename, str):
        m = _OUTPUT_SIDE.match(filename)
        if m:
            out = os.path.join(m["dir"], m["name"]) if m["dir"] else m["name"]
    if err in _WRITE_ONLY or (err in _ON_OUTPUT and out is not None):
        return Failure(
            "environment",
            f"cannot write {out or 'the output'}: {os.strerror(err)}",
            _HINTS.get(err, "check the permissions of the output folder, or choose another -o"),
        )
    return Failure("error", describe_exception(exc))


def environment_errors(results: Iterable[tuple[int, Any]]) -> Iterator[tuple[int, Any]]:
    """results, stopped by a WriteError at the first "environment" Failure: the run ends (its
    output rolled back by the writer) instead of recording a healthy episode as failed."""
    it = iter(results)
    try:
        for index, outcome in it:
            if isinstance(outcome, Failure) and outcome.kind == "environment":
                raise WriteError(outcome.message, hint=outcome.hint)
            yield index, outcome
    finally:
        close = getattr(it, "close", None)
        if close is not None:
            close()  # the executor's own clean-up: workers stopped, nothing left running


def memory_failure(memory_mb: int | None) -> Failure:
    if memory_mb is None:
        return Failure("memory", "out of memory")
    return Failure("memory", f"exceeded {memory_mb} MB memory limit")


class SerialExecutor(Executor):
    """Runs items one after another in this process: no isolation and no limits, for
    debugging (a debugger and print() just work) and for tiny inputs."""

    workers = 0

    def __init__(self, limits: Limits | None = None):
        self.limits = limits or Limits()

    def map(
        self, fn: Callable[[Any, Any], Any], items: Sequence[Any], context: Any = None
    ) -> Iterator[tuple[int, Any]]:
        return environment_errors(self._map(fn, items, context))

    def _map(
        self, fn: Callable[[Any, Any], Any], items: Sequence[Any], context: Any = None
    ) -> Iterator[tuple[int, Any]]:
        for index, item in enumerate(items):
            try:
                outcome = fn(context, item)
            except MemoryError:
                outcome = memory_failure(None)
            except Exception as exc:
                outcome = item_failure(exc)
            # Yield outside the try so an exception thrown into the generator is not
            # mistaken for the item's failure.
            yield index, outcome

    def close(self) -> None:
        pass
