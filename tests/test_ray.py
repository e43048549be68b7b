"""The Ray executor in local mode: same interface, same output bytes as the local pool."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from democli.executors import Failure, Limits, get_executor

pytest.importorskip("ray")

import executor_tasks  # noqa: E402  (the same module-level task functions the local pool is tested with)


@pytest.fixture(scope="module")
def ray_executor():
    # Ray's workers are separate processes started from the environment Ray starts with: they can
    # import this test directory's task module only if it is on their PYTHONPATH.
    tests = str(Path(__file__).resolve().parent)
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (tests, old) if p)
    try:
        with get_executor("ray", 2, Limits(timeout_s=5)) as ex:
            yield ex
    finally:
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old


def test_results_equal_serial(ray_executor):
    items = list(range(12))
    got = dict(ray_executor.map(executor_tasks.square_plus, items, 3))
    assert got == {i: executor_tasks.square_plus(3, x) for i, x in enumerate(items)}


@pytest.mark.parametrize("action, kind", [("raise", "error"), ("sleep", "timeout"), ("exit", "crash")])
def test_failures_are_reported_and_the_rest_succeed(ray_executor, action, kind):
    got = dict(ray_executor.map(executor_tasks.misbehave, list(range(6)), (3, action)))
    assert isinstance(got[3], Failure) and got[3].kind == kind, got[3]
    assert [got[i] for i in (0, 1, 2, 4, 5)] == [0, 10, 20, 40, 50]


def test_validate_report_identical_to_local(clean_sample, faulty_sample, tmp_path):
    from democli.pipeline import RunOptions
    from democli.pipeline.validate import validate
    from democli.version import canonical_json

    local = validate(faulty_sample, out=tmp_path / "local", run=RunOptions(workers=2, cache_dir=None))
    ray = validate(faulty_sample, out=tmp_path / "ray", run=RunOptions(workers=2, executor="ray", cache_dir=None))
    assert canonical_json(ray.report) == canonical_json(local.report)
    for name in ("dataset.json", "reports/validate.json"):
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "local" / name).read_bytes()
