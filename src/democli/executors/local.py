"""A small process pool in which one bad item costs one worker, never the run.

concurrent.futures marks the whole pool broken when a worker dies; parsing untrusted files
means workers will die (segfaults in C readers, memory limits), so this pool owns its
processes: each holds at most two items (one running, one waiting in its pipe), and a dead
or overdue one is replaced lazily; the item it was running fails, the waiting one runs elsewhere.

A map with another function or context on the same executor (a stage's second pass) gives the
idle workers the new task instead of starting new ones: they keep what they imported, so a run
pays each worker's start-up once, not once per map.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import signal
import sys
import threading
import time
from collections import deque
from multiprocessing.connection import wait
from typing import Any, Callable, Iterator, Sequence

from democli.executors.base import (
    Executor,
    Failure,
    Limits,
    WorkerStartError,
    describe_exception,
    environment_errors,
    item_failure,
    memory_failure,
)

_PROTOCOL = pickle.HIGHEST_PROTOCOL
_PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>
# Items sent to a worker ahead of its results: the next one is waiting in its pipe when it
# finishes, instead of the worker idling while the driver reads the result and sends another
# (~0.2 ms an item, 10-20% of a LeRobot episode's validate). More would only delay the
# items a crash sends back to the queue.
QUEUE_DEPTH = 2
RETASK = b"T"  # first byte of a message holding a new (fn, context); an item's pickle starts with 0x80


class _StartupFailed:
    """Sent instead of a first result when the worker cannot unpickle fn and context."""

    def __init__(self, message: str):
        self.message = message


def _die_with_parent(parent_pid: int) -> None:
    # The kernel signal covers a parent killed outright; it is tied to the thread that
    # started us, so the polling thread covers the rest, and macOS, which has no prctl.
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="democli-parent-watch", daemon=True).start()


def _limit_memory(memory_mb: int) -> None:
    try:
        import resource
    except ImportError:  # Windows has no rlimits; the timeout still bounds a runaway item
        return
    limit = memory_mb * 1024 * 1024
    _, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    try:
        # The hard limit too, so the parser running here cannot lift it again.
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    except (ValueError, OSError):  # macOS refuses some RLIMIT_AS values; time still bounds
        pass


def _worker_main(conn: Any, parent_pid: int, memory_mb: int | None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    _die_with_parent(parent_pid)
    if memory_mb is not None:
        _limit_memory(memory_mb)
    try:
        fn, context = pickle.loads(conn.recv_bytes())
    except EOFError:
        return
    except Exception as exc:
        conn.send_bytes(pickle.dumps(_StartupFailed(describe_exception(exc)), _PROTOCOL))
        return
    # A message starting with RETASK (a pickle never does) carries a new (fn, context): see LocalExecutor._run.
    # A test hook like version.crash_point's (tests/test_stage_framework.py): DEMOCLI_STOP_AT=
    # "worker-item:N" makes a worker SIGSTOP itself on its N-th item, so a test trips --timeout
    # on an event (a worker that never answers) rather than on a slow episode racing the clock.
    stop_at = os.environ.get("DEMOCLI_STOP_AT", "")
    stop_item = int(stop_at.rpartition(":")[2]) if stop_at.startswith("worker-item:") else 0
    done = 0
    while True:
        try:
            data = conn.recv_bytes()
        except EOFError:  # the parent closed our pipe: no more work
            return
        if data[:1] == RETASK:
            try:
                fn, context = pickle.loads(memoryview(data)[1:])
            except Exception as exc:
                conn.send_bytes(pickle.dumps(_StartupFailed(describe_exception(exc)), _PROTOCOL))
                return
            continue
        done += 1
        if done == stop_item:
            os.kill(os.getpid(), signal.SIGSTOP)
        try:
            result = fn(context, pickle.loads(data))
        except MemoryError:
            result = memory_failure(memory_mb)
        except Exception as exc:
            result = item_failure(exc)
        try:
            payload = pickle.dumps(result, _PROTOCOL)
        except MemoryError:
            payload = pickle.dumps(memory_failure(memory_mb), _PROTOCOL)
        except Exception as exc:
            failure = Failure("error", f"result cannot be sent back: {describe_exception(exc)}")
            payload = pickle.dumps(failure, _PROTOCOL)
        del result  # free it before blocking on the next item
        conn.send_bytes(payload)


def _describe_exit(exitcode: int | None) -> str:
    if exitcode is None:
        return "worker closed its connection"
    if exitcode < 0:
        try:
            return f"worker killed by signal {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"worker killed by signal {-exitcode}"
    return f"worker exited with code {exitcode}"


def _start_ignoring_sigint(proc: Any) -> None:
    """Start proc with SIGINT ignored from its first instruction: an ignored signal stays ignored
    across exec, so a Ctrl-C while the worker is still importing prints no KeyboardInterrupt
    traceback; the parent alone decides (it kills its workers and says it was interrupted)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        proc.start()
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        proc.start()
    finally:
        signal.signal(signal.SIGINT, previous)


class _Worker:
    def __init__(self, ctx: Any, setup: bytes, memory_mb: int | None):
        self.conn, child_conn = ctx.Pipe()
        self.proc = ctx.Process(
            target=_worker_main, name="democli-worker", daemon=True, args=(child_conn, os.getpid(), memory_mb)
        )
        _start_ignoring_sigint(self.proc)
        child_conn.close()  # so our end sees EOF when the worker dies
        self.queue: deque[int] = deque()  # items sent, in order: the head is running
        self.deadline: float | None = None  # the head's
        try:
            self.conn.send_bytes(setup)
        except OSError:
            pass  # it died at once; its first item reports the crash

    def kill(self) -> None:
        if self.proc.exitcode is None:
            self.proc.kill()
        self.proc.join()
        self.conn.close()


class LocalExecutor(Executor):
    def __init__(self, workers: int = 1, limits: Limits | None = None):
        if workers < 1:
            raise ValueError(f"LocalExecutor needs at least one worker, got {workers}")
        self.workers = workers
        self.limits = limits or Limits()
        self._ctx = multiprocessing.get_context("spawn")
        self._pool: list[_Worker] = []
        self._setup: bytes | None = None  # the (fn, context) the pool's workers hold
        self._running = False

    def map(
        self, fn: Callable[[Any, Any], Any], items: Sequence[Any], context: Any = None
    ) -> Iterator[tuple[int, Any]]:
        # Pickled here, not in the generator, so an unpicklable context fails at the call.
        return environment_errors(self._run(pickle.dumps((fn, context), _PROTOCOL), items))

    def close(self) -> None:
        """Stop idle workers and kill any a map left behind."""
        idle = [w for w in self._pool if not w.queue]
        for w in idle:
            w.conn.close()  # the worker sees EOF and exits on its own
        for w in idle:
            w.proc.join(timeout=2)
        for w in self._pool:
            w.kill()
        self._pool = []
        self._setup = None

    def _run(self, setup: bytes, items: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        if self._running:
            raise RuntimeError("map is already running on this executor; finish or close it first")
        self._running = True
        finished = False
        try:
            if setup != self._setup:  # workers hold the old fn and context: they are idle, so retask them
                for w in list(self._pool):
                    try:
                        w.conn.send_bytes(RETASK + setup)
                    except OSError:  # it died since: replaced when a worker is wanted
                        self._discard(w)
                self._setup = setup
            todo = deque(range(len(items)))
            while todo or any(w.queue for w in self._pool):
                yield from self._dispatch(todo, items)
                yield from self._collect(todo)
            finished = True
        finally:
            self._running = False
            if not finished:  # stopped early, raised or interrupted: leave nothing running
                for w in self._pool:
                    w.kill()
                self._pool = []

    def _worker_with_room(self) -> _Worker | None:
        """An idle worker, else a new one, else one with a single item queued."""
        for w in list(self._pool):
            if not w.queue and w.proc.exitcode is not None:
                self._discard(w)
        idle = next((w for w in self._pool if not w.queue), None)
        if idle is not None:
            return idle
        if len(self._pool) < self.workers:
            assert self._setup is not None  # set by _run before any worker is wanted
            self._pool.append(_Worker(self._ctx, self._setup, self.limits.memory_mb))
            return self._pool[-1]
        return next((w for w in self._pool if len(w.queue) < QUEUE_DEPTH), None)

    def _dispatch(self, todo: deque[int], items: Sequence[Any]) -> Iterator[tuple[int, object]]:
        while todo and (w := self._worker_with_room()) is not None:
            index = todo.popleft()
            try:
                data = pickle.dumps(items[index], _PROTOCOL)
            except Exception as exc:
                yield index, Failure("error", f"item cannot be sent to a worker: {describe_exception(exc)}")
                continue
            w.queue.append(index)
            if len(w.queue) == 1:
                self._start_clock(w)
            try:
                w.conn.send_bytes(data)
            except OSError:
                yield self._finish(w, self._crashed(w), todo)

    def _start_clock(self, w: _Worker) -> None:
        timeout = self.limits.timeout_s
        w.deadline = None if timeout is None else time.monotonic() + timeout

    def _collect(self, todo: deque[int]) -> Iterator[tuple[int, object]]:
        busy = [w for w in self._pool if w.queue]
        if not busy:
            return
        deadlines = [w.deadline for w in busy if w.deadline is not None]
        timeout = max(0.0, min(deadlines) - time.monotonic()) if deadlines else None
        ready = set(wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout))
        now = time.monotonic()
        for w in busy:
            if w.conn in ready:
                outcome = self._receive(w)
            elif w.proc.sentinel in ready:  # dead without closing the pipe (a child holds it)
                outcome = self._crashed(w)
            elif w.deadline is not None and now >= w.deadline:
                self._discard(w)
                outcome = Failure("timeout", f"exceeded {self.limits.timeout_s:g} s")
            else:
                continue
            yield self._finish(w, outcome, todo)

    def _receive(self, w: _Worker) -> Any:
        try:
            data = w.conn.recv_bytes()
        except (EOFError, OSError):
            return self._crashed(w)
        try:
            outcome = pickle.loads(data)
        except Exception as exc:
            return Failure("error", f"result cannot be read: {describe_exception(exc)}")
        if isinstance(outcome, _StartupFailed):
            raise WorkerStartError(f"a worker could not load its task: {outcome.message}")
        return outcome

    def _crashed(self, w: _Worker) -> Failure:
        w.proc.join(timeout=1)  # its pipe closed, so it is on its way out
        message = _describe_exit(w.proc.exitcode)
        self._discard(w)
        return Failure("crash", message)

    def _discard(self, w: _Worker) -> None:
        w.kill()
        self._pool.remove(w)

    def _finish(self, w: _Worker, outcome: Any, todo: deque[int]) -> tuple[int, object]:
        """The outcome belongs to the item at the head of w's queue: a worker runs its items in
        order. The items queued behind it go on running there, or, when the worker is gone
        (crashed, timed out), back to the front of todo for another worker."""
        index = w.queue.popleft()
        if w not in self._pool:
            todo.extendleft(reversed(w.queue))
            w.queue.clear()
        if w.queue:
            self._start_clock(w)
        else:
            w.deadline = None
        return index, outcome
