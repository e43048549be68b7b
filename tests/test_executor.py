"""The executors against real processes: no mocks, since what is under test is how the
pool survives processes that crash, hang, run out of memory or lose their parent."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import psutil
import pytest

import executor_tasks as tasks
from democli.errors import UsageError
from democli.executors import Failure, Limits, SerialExecutor, WorkerStartError, get_executor
from democli.executors.local import LocalExecutor

QUICK = Limits(memory_mb=None, timeout_s=30)


def run(executor, fn, items, context=None):
    with executor:
        return dict(executor.map(fn, items, context))


def _spawned_workers() -> set[int]:
    pids = set()
    for child in psutil.Process().children(recursive=True):
        try:
            if "spawn_main" in " ".join(child.cmdline()) and child.status() != psutil.STATUS_ZOMBIE:
                pids.add(child.pid)
        except psutil.NoSuchProcess:
            pass
    return pids


_before: set[int] = set()


@pytest.fixture(autouse=True)
def _note_workers_already_running():
    # Other test modules in the same session may leave executors open; count only ours.
    global _before
    _before = _spawned_workers()


def live_workers() -> list[int]:
    return sorted(_spawned_workers() - _before)


@pytest.mark.parametrize("workers", [0, 1, 2])
def test_results_equal_serial_map(workers):
    items = list(range(7))
    expected = {i: item * item + 5 for i, item in enumerate(items)}
    assert run(get_executor("local", workers, QUICK), tasks.square_plus, items, 5) == expected


def test_workers_zero_is_serial_and_one_is_a_pool():
    assert isinstance(get_executor("local", 0), SerialExecutor)
    assert isinstance(get_executor("local", 1), LocalExecutor)


def test_unknown_executor_is_a_usage_error():
    with pytest.raises(UsageError, match="unknown executor 'spark'; choose local"):
        get_executor("spark")
    with pytest.raises(UsageError):
        get_executor("local", -1)


def test_no_items_starts_no_worker():
    assert run(LocalExecutor(2, QUICK), tasks.square_plus, [], 0) == {}
    assert live_workers() == []


def test_one_worker_is_reused_across_items():
    pids = run(LocalExecutor(1, QUICK), tasks.pid, range(5))
    assert len(set(pids.values())) == 1 and os.getpid() not in pids.values()


def test_idle_workers_are_reused_by_the_next_map_of_the_same_task():
    with LocalExecutor(1, QUICK) as executor:
        first = dict(executor.map(tasks.pid, range(2)))
        second = dict(executor.map(tasks.pid, range(2)))
        assert set(first.values()) == set(second.values())
        assert len(live_workers()) == 1
    assert live_workers() == []


def test_the_next_map_of_another_task_runs_on_the_same_workers():
    """A stage's second pass (export's encoding after its facts) pays no worker start-up again."""
    with LocalExecutor(2, QUICK) as executor:
        first = dict(executor.map(tasks.pid, range(4)))
        assert dict(executor.map(tasks.square_plus, range(4), 1)) == {i: i * i + 1 for i in range(4)}
        third = dict(executor.map(tasks.pid, range(4)))
        assert set(third.values()) == set(first.values()) and len(set(first.values())) == 2
        assert len(live_workers()) == 2
    assert live_workers() == []


def test_a_new_task_a_worker_cannot_load_raises_and_stops_the_pool():
    executor = LocalExecutor(1, QUICK)
    assert dict(executor.map(tasks.pid, range(2)))
    with pytest.raises(WorkerStartError, match="ImportError: cannot load this in a worker"):
        dict(executor.map(tasks.square_plus, [1, 2], tasks.ExplodesInWorker()))
    assert live_workers() == []


def misbehaving_run(action, limits=QUICK, workers=2):
    items = list(range(6))
    results = run(LocalExecutor(workers, limits), tasks.misbehave, items, (3, action))
    assert sorted(results) == items  # every index exactly once
    assert all(results[i] == i * 10 for i in items if i != 3)
    assert live_workers() == []
    return results[3]


def test_segfault_is_a_crash_and_the_run_goes_on():
    assert misbehaving_run("segfault", workers=1) == Failure("crash", "worker killed by signal SIGSEGV")


def test_exit_mid_item_is_a_crash():
    assert misbehaving_run("exit") == Failure("crash", "worker exited with code 3")


def test_item_past_its_deadline_times_out():
    # The item sleeps 60 s: a Failure (not its result, 30) says it was killed at its deadline. The
    # deadline leaves the well-behaved items room for a worker's start-up on a loaded machine
    # (their clock starts when an item is sent), so no wall-clock budget decides the test.
    failure = misbehaving_run("sleep", Limits(memory_mb=None, timeout_s=10.0))
    assert failure == Failure("timeout", "exceeded 10 s")


def test_allocation_beyond_the_memory_limit_fails_the_item():
    failure = misbehaving_run("allocate", Limits(memory_mb=300, timeout_s=30))
    assert failure.kind in {"memory", "crash"}
    if failure.kind == "memory":
        assert failure.message == "exceeded 300 MB memory limit"


@pytest.mark.parametrize("workers", [0, 2])
def test_exception_is_an_error_with_its_type(workers):
    items = list(range(6))
    results = run(get_executor("local", workers, QUICK), tasks.misbehave, items, (3, "raise"))
    assert results[3] == Failure("error", "ValueError: bad item 3")
    assert results[4] == 40


def test_result_that_cannot_be_pickled_is_an_error():
    failure = misbehaving_run("unpicklable")
    assert failure.kind == "error" and failure.message.startswith("result cannot be sent back:")


def test_task_a_worker_cannot_load_raises():
    with pytest.raises(WorkerStartError, match="ImportError: cannot load this in a worker"):
        run(LocalExecutor(1, QUICK), tasks.square_plus, [1, 2], tasks.ExplodesInWorker())
    assert live_workers() == []


def test_stopping_early_leaves_no_live_worker():
    executor = LocalExecutor(2, QUICK)
    results = executor.map(tasks.first_fast_rest_slow, [0, 1, 1, 1])
    index, worker_pid = next(results)
    assert index == 0 and len(live_workers()) == 2
    results.close()
    assert live_workers() == []
    assert not psutil.pid_exists(worker_pid) or psutil.Process(worker_pid).status() == psutil.STATUS_ZOMBIE


def test_consumer_raising_leaves_no_live_worker():
    with pytest.raises(KeyError):
        with LocalExecutor(2, QUICK) as executor:
            for _ in executor.map(tasks.first_fast_rest_slow, [0, 1, 1]):
                raise KeyError("consumer failed")
    assert live_workers() == []


def start_parent(item_seconds):
    """A python process running a one-worker map; returns it and its worker's process."""
    here = Path(__file__).resolve().parent
    script = textwrap.dedent("""
        import sys
        sys.path[:0] = sys.argv[2:]
        import executor_tasks
        from democli.executors import Limits
        from democli.executors.local import LocalExecutor
        items = [float(sys.argv[1])]
        for _ in LocalExecutor(1, Limits(timeout_s=None)).map(executor_tasks.announce_and_sleep, items):
            pass
    """)
    parent = subprocess.Popen(
        [sys.executable, "-c", script, str(item_seconds), str(here), str(here.parent / "src")],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    return parent, psutil.Process(int(parent.stdout.readline()))


# Only a real hang reaches this: the waits below end on the process's exit, however loaded the machine.
HANG_S = 300


def wait_gone(process, seconds=HANG_S):
    """Wait for the process (not our child) to exit or become a zombie; False only on a hang."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            if process.status() == psutil.STATUS_ZOMBIE:
                return True
            process.wait(timeout=0.5)
            return True
        except psutil.TimeoutExpired:
            continue
        except psutil.NoSuchProcess:
            return True
    return False


@pytest.mark.parametrize("how", ["SIGKILL", "SIGINT"])
def test_stopping_the_parent_stops_its_workers(how):
    parent, worker = start_parent(60)
    try:
        parent.send_signal(getattr(signal, how))
        parent.wait(timeout=HANG_S)
        if not wait_gone(worker):
            worker.kill()
            pytest.fail(f"worker outlived its parent's {how} by {HANG_S} s")
    finally:
        parent.kill()
        parent.wait()
        parent.stdout.close()
