"""Executors map a picklable function over work items; they know nothing of robots."""

from __future__ import annotations

from democli.errors import UsageError
from democli.executors.base import (
    Executor,
    Failure,
    Limits,
    SerialExecutor,
    WorkerStartError,
)

__all__ = ["Executor", "Failure", "Limits", "SerialExecutor", "WorkerStartError", "get_executor"]


def get_executor(
    name: str = "local", workers: int = 1, limits: Limits | None = None, address: str | None = None
) -> Executor:
    """``local`` (a process pool; 0 workers runs in-process) or ``ray`` (address: a running
    cluster, ``auto``, or None to start one on this machine)."""
    if workers < 0:
        raise UsageError(f"workers must be 0 or more, got {workers}")
    if name == "local":
        if workers == 0:
            return SerialExecutor(limits)
        # Imported here so that commands which never run a map do not load multiprocessing.
        from democli.executors.local import LocalExecutor

        return LocalExecutor(workers, limits)
    if name == "ray":
        from democli.executors.ray_executor import RayExecutor

        return RayExecutor(workers, limits, address)
    raise UsageError(f"unknown executor {name!r}; choose local or ray")
