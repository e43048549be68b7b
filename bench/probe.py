"""Time and memory of `democli probe` on the embedded default (make dataset's 06-normalize).

    python bench/probe.py [--episodes 200] [--workers 2] [--repeats 2] [--work DIR] [--json FILE]

Builds the chain `make dataset` runs — synth (realistic faults) → validate → clean → dedup →
filter → split → normalize — into the work folder, then times `democli probe V -j N` as a
subprocess, sampling the peak RSS and PSS of its process tree. The target (docs/probe.md): under
60 s on 2 cores. Also prints the verdict, the best action shift and the findings, which must be
none on this sample (its injected faults were cleaned or filtered away before normalize).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
from pathlib import Path

from common import DEMOCLI, finish, fmt, measure, summary

CHAIN = (
    ("01-validate", ["validate"]),
    ("02-clean", ["clean", "--repair", "quaternions"]),
    ("03-dedup", ["dedup"]),
    ("04-filter", ["filter", "--drop-bottom", "0.10"]),
    ("05-split", ["split"]),
    ("06-normalize", ["normalize"]),
)


def build(work: Path, episodes: int, workers: int) -> Path:
    previous = work / "00-sample"
    if not previous.exists():
        measure(
            DEMOCLI
            + [
                "synth",
                str(previous),
                "--episodes",
                str(episodes),
                "--seed",
                "0",
                "--faults",
                "realistic",
                "--workers",
                str(workers),
            ],
            ok=(0,),
        )
    for name, (stage, *opts) in CHAIN:
        out = work / name
        if not out.exists():
            measure(
                DEMOCLI
                + [stage, str(previous), "-o", str(out), *opts, "--workers", str(workers), "--report-format", "json"],
                ok=(0,),
            )
        previous = out
    return previous


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--quick", action="store_true", help="1 repeat")
    args = ap.parse_args()
    keep = args.work is not None
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-probe-"))
    work.mkdir(parents=True, exist_ok=True)
    version = build(work, args.episodes, args.workers)
    runs = []
    for _ in range(1 if args.quick else args.repeats):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        run = measure(DEMOCLI + ["probe", str(version), "-j", str(args.workers), "--report-format", "json"], ok=(0, 1))
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        # CPU seconds of the run's process tree: what the wall time would be on an idle core
        run["cpu_s"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        runs.append(run)
    report = json.loads(runs[-1]["stdout"])
    p = report["probe"]
    results = {
        "name": "probe",
        "episodes": args.episodes,
        "workers": args.workers,
        "s": summary([r["s"] for r in runs]),
        "cpu_s": summary([r["cpu_s"] for r in runs]),
        "load_1min": __import__("os").getloadavg()[0],
        "pss_mb": summary([r["pss_mb"] for r in runs]),
        "rows": p["rows"],
        "verdict": p["verdict"],
        "best_shift": p["alignment"]["best_shift"],
        "val_loss": p["val_loss"][-1],
        "baseline_val_loss": p["baseline_val_loss"],
        "findings": [f"{f['code']} {f['key'] or ''}".strip() for f in report["findings"]],
        "target_s": 60,
        "ok": max(r["s"] for r in runs) < 60,
    }
    print(
        f"probe on {args.episodes} episodes ({p['rows']['train']} train rows, {p['rows']['val']} val): "
        f"{fmt(results['s'])} wall, {fmt(results['cpu_s'])} CPU (1-min load {results['load_1min']:.1f}), "
        f"peak PSS {results['pss_mb']['max']:.0f} MB; {p['verdict']}, best shift "
        f"{p['alignment']['best_shift']:+d}, findings {results['findings'] or 'none'}; "
        f"target under 60 s: {'met' if results['ok'] else 'MISSED'}",
        flush=True,
    )
    finish(results, args.json, work, keep)
    sys.exit(0 if results["ok"] else 1)


if __name__ == "__main__":
    main()
