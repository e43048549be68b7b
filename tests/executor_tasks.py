"""Task functions for tests/test_executor.py: spawned workers import them by module name,
so they live in a plain module rather than in the test file."""

from __future__ import annotations

import multiprocessing
import os
import signal
import time


def square_plus(context, item):
    return item * item + context


def pid(context, item):
    return os.getpid()


def misbehave(context, item):
    """Most items succeed; the one named in context does what its name says."""
    bad, action = context
    if item != bad:
        return item * 10
    if action == "segfault":
        os.kill(os.getpid(), signal.SIGSEGV)
    if action == "exit":
        os._exit(3)
    if action == "sleep":
        time.sleep(60)
    if action == "allocate":
        return len(bytearray(2 * 1024**3))
    if action == "raise":
        raise ValueError(f"bad item {item}")
    if action == "unpicklable":
        return lambda: None
    raise AssertionError(f"unknown action {action}")


def first_fast_rest_slow(context, item):
    if item:
        time.sleep(60)
    return os.getpid()


def announce_and_sleep(context, item):
    print(os.getpid(), flush=True)
    time.sleep(item)


def _explode_in_worker():
    if multiprocessing.parent_process() is not None:
        raise ImportError("cannot load this in a worker")
    return ExplodesInWorker()


class ExplodesInWorker:
    """Pickles fine in the parent and fails to unpickle in a worker."""

    def __reduce__(self):
        return (_explode_in_worker, ())
