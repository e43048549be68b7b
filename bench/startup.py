"""What a worker costs to start: `democli validate` on a few synthetic episodes with -j 0, 1 and 2.

The command runs the way a user runs it, from a script file like the installed `democli` entry
point (a spawned worker re-runs its main script), interleaved and repeated; each run's wall time,
CPU time (driver and workers) and the 1-minute load before and after are recorded. On a handful of
episodes the work itself is small, so CPU(-j 1) - CPU(-j 0) is about one worker's start-up and
wall(-j 2) / wall(-j 0) says whether asking for workers ever makes a small run slower. Wall times
on a loaded machine include waiting for a core: the CPU figures are the ones to compare then.

    python bench/startup.py [--episodes 4] [--repeats 5] [--work DIR] [--json PATH] [--against SRC]

--against SRC also runs every command with another source tree (an older democli's src/) first
on the path, interleaved with this one's, so a change's before and after share the same load.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import cpu_model, env, loaded, measure  # noqa: E402

ENTRY = "import sys\nfrom democli.cli.app import main\nif __name__ == '__main__':\n    sys.exit(main())\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--against", type=Path, default=None, help="another src/ tree to compare, interleaved")
    ap.add_argument("--quick", action="store_true", help="3 repeats")
    args = ap.parse_args()
    if args.quick:
        args.repeats = 3
    work = args.work or Path(tempfile.mkdtemp(prefix="democli-startup-"))
    work.mkdir(parents=True, exist_ok=True)
    entry = work / "democli"
    entry.write_text(ENTRY)
    folder = work / f"synth-{args.episodes}"
    if not folder.exists():
        subprocess.run(
            [sys.executable, str(entry), "synth", str(folder), "--episodes", str(args.episodes)],
            check=True,
            env=env(),
            stdout=subprocess.DEVNULL,
        )
    cmd = [sys.executable, str(entry), "validate", str(folder), "--no-cache", "--report-format", "json"]
    trees = {"this": env()}
    if args.against:
        trees["against"] = env({"PYTHONPATH": str(args.against.resolve())})
    for environ in trees.values():
        measure(cmd + ["-j", "0"], environ=environ)  # warm the page cache
    runs: dict[str, list[dict]] = {f"{t} -j {j}": [] for t in trees for j in ("0", "1", "2")}
    for _ in range(args.repeats):
        for key in runs:
            tree, _, j = key.partition(" -j ")
            runs[key].append(measure(cmd + ["-j", j], environ=trees[tree]))
    out = {"episodes": args.episodes, "cpu": cpu_model(), "cores": os.cpu_count(), "runs": {}}
    print(f"democli validate on {args.episodes} synthetic episodes, {args.repeats} repeats, {cpu_model()}")
    for j, rs in runs.items():
        s = [r["s"] for r in rs]
        c = [r["cpu_s"] for r in rs]
        loads = [x for r in rs for x in r["load"]]
        out["runs"][j] = {
            "s": statistics.median(s),
            "cpu_s": statistics.median(c),
            "s_all": s,
            "cpu_all": c,
            "load": [min(loads), max(loads)],
        }
        print(
            f"  {j}: wall {statistics.median(s):.2f} s ({min(s):.2f}-{max(s):.2f}), CPU "
            f"{statistics.median(c):.2f} s ({min(c):.2f}-{max(c):.2f}), load {min(loads):.1f}-{max(loads):.1f}"
            + ("  UNDER LOAD" if loaded(loads) else "")
        )
    r = out["runs"]
    out["under_load"] = loaded([x for j in r.values() for x in j["load"]])
    for t in trees:
        f = out.setdefault(t, {})
        f["worker start-up cpu_s"] = r[f"{t} -j 1"]["cpu_s"] - r[f"{t} -j 0"]["cpu_s"]
        f["j2 / j0 wall"] = r[f"{t} -j 2"]["s"] / r[f"{t} -j 0"]["s"]
        f["j2 / j0 cpu"] = r[f"{t} -j 2"]["cpu_s"] / r[f"{t} -j 0"]["cpu_s"]
        print(
            f"  {t}: one worker's start-up, CPU(-j 1) - CPU(-j 0): {f['worker start-up cpu_s']:.2f} s; "
            f"-j 2 / -j 0: {f['j2 / j0 wall']:.2f}x wall, {f['j2 / j0 cpu']:.2f}x CPU"
        )
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
