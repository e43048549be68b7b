"""The Ray executor's overhead against the local pool on one machine, and a two-node run on loopback.

    python bench/ray.py [--episodes 500] [--repeats 3] [--work DIR] [--json F] [--quick] [--no-nodes]

On the same LeRobot v3.0 dataset (bench/lerobot_data.py), as subprocesses with the cache off:
  local   `democli validate -j 2`
  ray     `democli validate -j 2 --executor ray` (Ray local mode: `ray.init(num_cpus=2)` in the driver)
Ray's start-up (a GCS, a raylet, worker processes) is inside its figure; the ratio ray / local is
expected above 1 on one machine and is printed. Then two Ray nodes are started as separate
processes on loopback (`ray start --head --num-cpus=1` and `ray start --address=... --num-cpus=1`),
validate runs against them with `--ray-address`, and the episodes each node ran are printed (from
the executor's LAST_NODES) along with whether the report equals the local one byte for byte.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import DEMOCLI, env, finish, fmt, measure, summary  # noqa: E402

import lerobot_data  # noqa: E402

DRIVER = """
import json, sys, time
import ray
address, nodes_file = sys.argv[1], sys.argv[2]
ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
deadline = time.monotonic() + 90
while sum(1 for n in ray.nodes() if n["Alive"]) < 2 and time.monotonic() < deadline:
    time.sleep(0.5)
ray.shutdown()
from democli.cli.app import main
from democli.executors import ray_executor
sys.argv = ["democli", *sys.argv[3:]]
code = 0
try:
    main()
except SystemExit as exc:
    code = exc.code or 0
open(nodes_file, "w").write(json.dumps(ray_executor.LAST_NODES))
sys.exit(code)
"""


def two_nodes(folder: Path, work: Path) -> dict:
    ray_bin = Path(sys.executable).parent / "ray"
    if not ray_bin.is_file():
        return {"skipped": "no ray command beside this Python"}
    temp_dir = tempfile.mkdtemp(prefix="dray", dir="/tmp")  # Ray's socket paths have a length limit
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"127.0.0.1:{port}"
    common = ["--block", "--num-cpus=1", "--node-ip-address=127.0.0.1", "--disable-usage-stats"]
    procs = []
    e = env({"RAY_USAGE_STATS_ENABLED": "0"})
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
                env=e,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        deadline = time.monotonic() + 60
        while not list(Path(temp_dir).glob("session_*/logs")) and time.monotonic() < deadline:
            time.sleep(0.5)
        procs.append(
            subprocess.Popen(
                [str(ray_bin), "start", f"--address={address}", *common],
                env=e,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        nodes_file = work / "nodes.json"
        args = [
            "validate",
            str(folder),
            "--contract",
            str(folder / "contract.yaml"),
            "--no-cache",
            "--report-format",
            "json",
            "--report-file",
            str(work / "ray-nodes.json"),
            "--executor",
            "ray",
            "--ray-address",
            address,
            "-j",
            "2",
        ]
        r = measure([sys.executable, "-c", DRIVER, address, str(nodes_file), *args], environ=e)
        nodes = json.loads(nodes_file.read_text())
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        shutil.rmtree(temp_dir, ignore_errors=True)
    local = work / "local-report.json"
    subprocess.run(
        DEMOCLI
        + [
            "validate",
            str(folder),
            "--contract",
            str(folder / "contract.yaml"),
            "--no-cache",
            "--report-format",
            "json",
            "--report-file",
            str(local),
            "-j",
            "2",
        ],
        env=env(),
    )
    return {
        "s": r["s"],
        "nodes": sorted(nodes.values()),
        "identical_to_local": (work / "ray-nodes.json").read_bytes() == local.read_bytes(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="200 episodes, 2 repeats")
    ap.add_argument("--no-nodes", action="store_true", help="skip the two-node run")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if args.quick:
        args.episodes, args.repeats = 200, 2
    from importlib import metadata

    try:  # not `import ray`: this script's own folder comes first on sys.path and is named ray.py
        metadata.version("ray")
    except metadata.PackageNotFoundError:
        print("*** SKIPPED: Ray is not installed (pip install 'democli[ray]') ***")
        if args.json:
            args.json.write_text(json.dumps({"skipped": "ray not installed"}) + "\n")
        return
    work = args.work or Path(tempfile.mkdtemp(prefix="democli-ray-"))
    folder = work / f"lerobot-{args.episodes}"
    if not (folder / "faults.json").is_file():
        lerobot_data.build(folder, args.episodes)
    base = DEMOCLI + [
        "validate",
        str(folder),
        "--contract",
        str(folder / "contract.yaml"),
        "--no-cache",
        "--report-format",
        "json",
        "-j",
        "2",
    ]
    runs: dict[str, list[dict]] = {"local": [], "ray": []}
    for _ in range(args.repeats):
        runs["local"].append(measure(base))
        runs["ray"].append(measure(base + ["--executor", "ray"], environ=env({"RAY_USAGE_STATS_ENABLED": "0"})))
        print(f"  local {runs['local'][-1]['s']:.2f} s   ray {runs['ray'][-1]['s']:.2f} s", flush=True)
    same = runs["local"][-1]["stdout"] == runs["ray"][-1]["stdout"]
    out = {
        "episodes": args.episodes,
        "times": {k: summary([r["s"] for r in v]) for k, v in runs.items()},
        "pss_mb": {k: summary([r["pss_mb"] for r in v]) for k, v in runs.items()},
        "identical_reports": same,
    }
    out["ratio ray / local"] = out["times"]["ray"]["median"] / out["times"]["local"]["median"]
    print(
        f"{args.episodes} episodes: local {fmt(out['times']['local'])}, ray local mode {fmt(out['times']['ray'])}; "
        f"ratio {out['ratio ray / local']:.2f}x; reports identical: {same}"
    )
    if not args.no_nodes:
        out["two_nodes"] = two_nodes(folder, work)
        print(f"two nodes on loopback: {json.dumps(out['two_nodes'])}")
    finish(out, args.json, work, keep=args.work is not None)


if __name__ == "__main__":
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    main()
