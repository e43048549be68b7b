"""Ray executor: the same map over a Ray cluster, for datasets that outgrow one machine.

Items are shipped to tasks as they are (the pipeline's items are episode references, so
workers read the shared filesystem by path); the context is put in the object store once.
At most two tasks per worker are in flight, so results stream back and the driver's
memory stays bounded. Per-item time limits are enforced by cancelling overrunning tasks;
memory is left to Ray's own out-of-memory killer, because an address-space limit inside a
shared Ray worker process would break Ray itself.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Iterator, Sequence

from democli.errors import UsageError
from democli.executors.base import Executor, Failure, Limits, describe_exception, environment_errors, item_failure

IN_FLIGHT_PER_WORKER = 2


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise UsageError(
            "--executor ray needs Ray, which is not installed", hint="pip install 'democli[ray]'"
        ) from None
    return ray


# Node id -> items run there, for the last map in this driver process. Only tests and
# benchmarks read it (to see that a multi-node run partitioned the episodes); results and
# output bytes never depend on it.
LAST_NODES: dict[str, int] = {}


def _call(fn: Callable[[Any, Any], Any], context: Any, item: Any) -> tuple[str, Any]:
    import ray

    return ray.get_runtime_context().get_node_id(), fn(context, item)


class RayExecutor(Executor):
    def __init__(self, workers: int, limits: Limits | None = None, address: str | None = None):
        self.ray = _import_ray()
        self.workers = max(1, workers)
        self.limits = limits or Limits()
        self._started_here = False
        if not self.ray.is_initialized():
            options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
            if address:
                options["address"] = address
            else:
                options["num_cpus"] = self.workers
            try:
                self.ray.init(**options)
            except ConnectionError as exc:
                raise UsageError(
                    f"cannot reach the Ray cluster at {address}: {exc}",
                    hint="start it with `ray start --head`, or pass --ray-address auto",
                ) from None
            self._started_here = True
        self._remote = self.ray.remote(max_retries=0, num_cpus=1)(_call)

    def _failure(self, exc: BaseException) -> Failure:
        ex = self.ray.exceptions
        if isinstance(exc, getattr(ex, "OutOfMemoryError", ())):
            return Failure("memory", "killed by Ray's memory monitor")
        if isinstance(exc, (ex.WorkerCrashedError, getattr(ex, "NodeDiedError", ex.WorkerCrashedError))):
            return Failure("crash", "Ray worker died")
        if isinstance(exc, ex.TaskCancelledError):
            return Failure("timeout", f"exceeded {self.limits.timeout_s:g} s")
        if isinstance(exc, ex.RayTaskError):
            cause = getattr(exc, "cause", None)
            if isinstance(cause, MemoryError):
                return Failure("memory", "out of memory")
            return item_failure(cause if cause is not None else exc)
        return Failure("error", describe_exception(exc))

    def map(
        self, fn: Callable[[Any, Any], Any], items: Sequence[Any], context: Any = None
    ) -> Iterator[tuple[int, Any]]:
        return environment_errors(self._map(fn, items, context))

    def _map(
        self, fn: Callable[[Any, Any], Any], items: Sequence[Any], context: Any = None
    ) -> Iterator[tuple[int, Any]]:
        ray = self.ray
        context_ref = ray.put(context)
        # index, and when the task could start: its --timeout counts from when one of the
        # workers was free for it (at most `workers` run at once), not from its submission, so
        # a task queued behind a slow or crashed one is not charged for the wait.
        pending: dict[Any, tuple[int, float | None]] = {}
        next_index = 0
        limit = self.workers * IN_FLIGHT_PER_WORKER
        timed_out: set[Any] = set()
        LAST_NODES.clear()
        try:
            while next_index < len(items) or pending:
                while next_index < len(items) and len(pending) < limit:
                    ref = self._remote.remote(fn, context_ref, items[next_index])
                    pending[ref] = (next_index, None)
                    next_index += 1
                now = time.monotonic()
                for ref in list(pending)[: self.workers]:  # submitted first, so run first
                    if pending[ref][1] is None:
                        pending[ref] = (pending[ref][0], now)
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
                if self.limits.timeout_s is not None:
                    now = time.monotonic()
                    for ref, (_, started) in pending.items():
                        if ref not in timed_out and started is not None and now - started > self.limits.timeout_s:
                            ray.cancel(ref, force=True)
                            timed_out.add(ref)
                for ref in ready:
                    index, _ = pending.pop(ref)
                    try:
                        node, outcome = ray.get(ref)
                        LAST_NODES[node] = LAST_NODES.get(node, 0) + 1
                    except Exception as exc:
                        outcome = (
                            Failure("timeout", f"exceeded {self.limits.timeout_s:g} s")
                            if ref in timed_out
                            else self._failure(exc)
                        )
                    timed_out.discard(ref)
                    yield index, outcome
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)

    def close(self) -> None:
        if self._started_here and self.ray.is_initialized():
            self.ray.shutdown()
            self._started_here = False
