"""What every executor shares: the limits it enforces, the failures it reports, its shape.

An executor maps a module-level function over work items and knows nothing of what the
items are; the pipeline turns each Failure into a finding for that item.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterator, Protocol, Sequence

from democli.errors import DemocliError, UsageError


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
    kind: str  # "crash" | "timeout" | "memory" | "error"
    message: str  # one line a user can read


class WorkerStartError(DemocliError):
    """A worker could not load the function or context it was given, so no item can run."""


class Executor(Protocol):
    workers: int

    def map(self, fn: Callable[[Any, Any], Any], items: Sequence[Any],
            context: Any = None) -> Iterator[tuple[int, Any]]:
        """Yield (index, fn(context, item) or Failure) as results arrive, each index once."""
        ...

    def close(self) -> None:
        ...

    # Executors that subclass this protocol inherit these, so every one is a context manager.
    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def describe_exception(exc: BaseException) -> str:
    text = " ".join(line.strip() for line in str(exc).splitlines() if line.strip())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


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

    def map(self, fn: Callable[[Any, Any], Any], items: Sequence[Any],
            context: Any = None) -> Iterator[tuple[int, Any]]:
        for index, item in enumerate(items):
            try:
                outcome = fn(context, item)
            except MemoryError:
                outcome = memory_failure(None)
            except Exception as exc:
                outcome = Failure("error", describe_exception(exc))
            # Yield outside the try so an exception thrown into the generator is not
            # mistaken for the item's failure.
            yield index, outcome

    def close(self) -> None:
        pass
