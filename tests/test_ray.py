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
        with get_executor("ray", 2, Limits(timeout_s=None)) as ex:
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
    # Only the sleeping item needs a time limit: the others are judged by the event itself (an
    # exception, a dead worker), never by a budget that a loaded machine's worker restart exceeds.
    # The second executor shares the fixture's Ray session.
    limits = Limits(timeout_s=5 if action == "sleep" else None)
    with get_executor("ray", 2, limits) as ex:
        got = dict(ex.map(executor_tasks.misbehave, list(range(6)), (3, action)))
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


# -- two Ray nodes on loopback ---------------------------------------------------------------------

DRIVER = """
import json, sys, time
import ray

address, nodes_file = sys.argv[1], sys.argv[2]
ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
deadline = time.monotonic() + 90
while sum(1 for n in ray.nodes() if n["Alive"]) < 2:
    if time.monotonic() > deadline:
        raise SystemExit("the second Ray node never joined")
    time.sleep(0.5)
ray.shutdown()

from democli.cli.app import main
from democli.executors import ray_executor

sys.argv = ["democli", *sys.argv[3:]]
try:
    main()
except SystemExit as exc:
    code = exc.code or 0
else:
    code = 0
with open(nodes_file, "w") as fh:
    json.dump(ray_executor.LAST_NODES, fh)
sys.exit(code)
"""


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(procs, temp_dir: str) -> None:
    """Stop what this test started: the two `ray start --block` processes (which stop their
    node's daemons), then any daemon still naming this test's temp dir."""
    import signal

    import psutil

    for p in reversed(procs):
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in reversed(procs):
        try:
            p.wait(timeout=30)
        except Exception:
            p.kill()
    for proc in psutil.process_iter(["pid", "cmdline"]):
        try:
            if any(temp_dir in part for part in (proc.info["cmdline"] or [])):
                proc.kill()
        except psutil.Error:
            pass


@pytest.mark.slow
def test_two_nodes_partition_the_episodes_and_match_local(faulty_sample, tmp_path):
    import json
    import shutil
    import subprocess
    import sys
    import tempfile
    import time

    ray_bin = Path(sys.executable).parent / "ray"
    if not ray_bin.is_file():
        pytest.skip("the ray command is not installed beside this Python")
    src = Path(__file__).resolve().parent.parent / "src"
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(
            [str(src)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])
        ),
        "RAY_USAGE_STATS_ENABLED": "0",
    }
    temp_dir = tempfile.mkdtemp(prefix="dray", dir="/tmp")  # short: Ray's socket paths have a length limit
    port = _free_port()
    address = f"127.0.0.1:{port}"
    common = ["--block", "--num-cpus=1", "--node-ip-address=127.0.0.1", "--disable-usage-stats"]
    procs = []
    try:
        procs.append(
            subprocess.Popen(
                [
                    str(ray_bin),
                    "start",
                    "--head",
                    f"--port={port}",
                    f"--temp-dir={temp_dir}",
                    "--include-dashboard=false",
                    *common,
                ],
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        deadline = time.monotonic() + 60
        while not list(Path(temp_dir).glob("session_*/logs")):  # the head is up once its session exists
            assert procs[0].poll() is None, "ray start --head exited"
            assert time.monotonic() < deadline, "the Ray head did not start"
            time.sleep(0.5)
        procs.append(
            subprocess.Popen(
                [str(ray_bin), "start", f"--address={address}", *common],
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        nodes_file = tmp_path / "nodes.json"
        common_args = ["validate", str(faulty_sample), "--no-cache", "--report-format", "json"]
        ray_run = subprocess.run(
            [
                sys.executable,
                "-c",
                DRIVER,
                address,
                str(nodes_file),
                *common_args,
                "-o",
                str(tmp_path / "ray"),
                "--report-file",
                str(tmp_path / "ray.json"),
                "--executor",
                "ray",
                "--ray-address",
                address,
                "--workers",
                "2",
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=240,
        )
        assert ray_run.returncode == 0, ray_run.stderr[-3000:]
    finally:
        _stop(procs, temp_dir)
        shutil.rmtree(temp_dir, ignore_errors=True)
    local = subprocess.run(
        [
            sys.executable,
            "-m",
            "democli",
            *common_args,
            "-o",
            str(tmp_path / "local"),
            "--report-file",
            str(tmp_path / "local.json"),
            "--workers",
            "2",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert local.returncode == 0, local.stderr[-3000:]
    assert (tmp_path / "ray.json").read_bytes() == (tmp_path / "local.json").read_bytes()
    for name in ("dataset.json", "reports/validate.json"):
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "local" / name).read_bytes()
    nodes = json.loads(nodes_file.read_text())
    episodes = json.loads((tmp_path / "local.json").read_text())["episodes"]["checked"]
    assert len(nodes) == 2, nodes  # both nodes ran tasks
    assert sum(nodes.values()) == episodes and min(nodes.values()) > 0
