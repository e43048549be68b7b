"""`make dataset` on the embedded default, stage by stage: the README's main job, timed as a user runs it.

The Makefile is the one definition of the chain: this runs `make dataset` itself, from an empty OUT,
with a venv folder whose `democli` is a timing wrapper around this tree's democli (same
interpreter; `PYTHONPATH` points at src/). Each call records its wall time and its CPU time: user
and system of the call and every process below it — the wrapper is a child subreaper, so the
forkserver's workers, which their own parent never waits for in the driver, are reaped and counted
too. The whole run's wall and CPU time are measured around `make` the same way.

    python bench/dataset.py [--repeats 1] [--work DIR] [--json PATH] [--make-args "EPISODES=40"]

The 1-minute load average before and after each run is recorded; on a loaded machine compare the
CPU times. The target (issue: at most 40 s after the venv exists) is on the wall time of the run.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import ROOT, children_cpu, cpu_model, env, loaded  # noqa: E402

# The timing wrapper: run democli as a child, become the reaper of everything below it, wait for
# all of it, and append one JSON line (argv, wall s, CPU s of the whole subtree) to $TIMES.
WRAPPER = """#!{python}
import ctypes, json, os, resource, subprocess, sys, time
PR_SET_CHILD_SUBREAPER = 36
ctypes.CDLL(None).prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)
start = time.perf_counter()
rc = subprocess.call([sys.executable, "-m", "democli", *sys.argv[1:]])
while True:  # orphaned workers (a forkserver's) are ours now: wait for every one of them
    try:
        os.wait()
    except ChildProcessError:
        break
wall = time.perf_counter() - start
r = resource.getrusage(resource.RUSAGE_CHILDREN)
with open(os.environ["DEMOCLI_BENCH_TIMES"], "a") as fh:
    fh.write(json.dumps({{"argv": sys.argv[1:], "s": wall, "cpu_s": r.ru_utime + r.ru_stime, "rc": rc}}) + "\\n")
sys.exit(rc)
"""


def stage_of(argv: list[str]) -> str:
    """The stage a democli call ran: its command, with export's format (`export lerobot`)."""
    if not argv:
        return "?"
    if argv[0] == "export" and "--to" in argv:
        return f"export {argv[argv.index('--to') + 1]}"
    return argv[0]


def one_run(work: Path, make_args: list[str], index: int) -> dict:
    venv = work / "venv"
    (venv / "bin").mkdir(parents=True, exist_ok=True)
    python = venv / "bin" / "python"
    if not python.exists():
        python.symlink_to(sys.executable)
    wrapper = venv / "bin" / "democli"
    wrapper.write_text(WRAPPER.format(python=sys.executable))
    wrapper.chmod(0o755)
    (venv / ".installed").touch()  # the venv "exists": make must not try to build it
    out = work / f"build-{index}"
    shutil.rmtree(out, ignore_errors=True)
    times = work / f"times-{index}.jsonl"
    times.unlink(missing_ok=True)
    load_before = os.getloadavg()[0]
    cpu0 = children_cpu()
    t0 = time.perf_counter()
    proc = subprocess.run(
        ["make", "--no-print-directory", "dataset", f"OUT={out}", f"VENV={venv}", *make_args],
        cwd=ROOT,
        env=env({"DEMOCLI_BENCH_TIMES": str(times)}),
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    cpu = children_cpu() - cpu0
    if proc.returncode != 0:
        raise SystemExit(f"make dataset failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    calls = [json.loads(line) for line in times.read_text().splitlines()]
    stages: dict[str, dict[str, float]] = {}
    for c in calls:
        s = stages.setdefault(stage_of(c["argv"]), {"s": 0.0, "cpu_s": 0.0})
        s["s"] += c["s"]
        s["cpu_s"] += c["cpu_s"]
    shutil.rmtree(out, ignore_errors=True)
    return {"s": wall, "cpu_s": cpu, "load": [load_before, os.getloadavg()[0]], "stages": stages}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--make-args", default="", help='extra make variables, e.g. "EPISODES=40"')
    ap.add_argument("--quick", action="store_true", help="40 episodes, one run")
    args = ap.parse_args()
    make_args = shlex.split(args.make_args) + (["EPISODES=40"] if args.quick else [])
    work = args.work or Path(tempfile.mkdtemp(prefix="democli-dataset-"))
    work.mkdir(parents=True, exist_ok=True)
    runs = [one_run(work, make_args, i) for i in range(args.repeats)]
    med = statistics.median
    names = list(runs[0]["stages"])
    print(f"make dataset {' '.join(make_args) or '(embedded default)'}: {args.repeats} run(s), {cpu_model()}")
    loads = ", ".join(f"{r['load'][0]:.1f} -> {r['load'][1]:.1f}" for r in runs)
    print(f"load before/after each run: {loads}")
    print("| stage | wall s | CPU s |")
    print("|---|---|---|")
    for name in names:
        print(
            f"| {name} | {med(r['stages'][name]['s'] for r in runs):.1f} | {med(r['stages'][name]['cpu_s'] for r in runs):.1f} |"
        )
    wall, cpu = med(r["s"] for r in runs), med(r["cpu_s"] for r in runs)
    print(f"| whole run | {wall:.1f} | {cpu:.1f} |")
    under = any(loaded(r["load"]) for r in runs)
    print(
        f"target: at most 40 s wall: {'met' if wall <= 40 else 'not met'} ({wall:.1f} s){' — under load' if under else ''}"
    )
    figures = {"runs": runs, "make_args": make_args, "wall_s": wall, "cpu_s": cpu, "under_load": under}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2, sort_keys=True) + "\n")
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
