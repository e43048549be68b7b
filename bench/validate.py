"""Throughput and memory of `democli validate` against a plain h5py loop reading the same arrays.

    python bench/validate.py [--episodes 200 2000] [--repeats 3] [--work DIR]

For each size: generates synthetic episodes (two 96x96 cameras, realistic faults), then
times, in one process run and alternating so both see the same page cache:
  baseline       a plain h5py loop reading every non-image array and the metadata (no pixels)
  baseline-sampled  the same plus the frames the default level decodes for C202/C203 (8 a camera,
                 evenly spaced, as checks/cameras.py picks them): exactly what validate reads
  baseline-deep  the same plus every image chunk (what --deep reads)
  democli -j1/-j2, and --deep -j2, as subprocesses with the cache off
and samples the peak RSS of democli's whole process tree (driver plus workers).
Prints min/median/max and the ratios to the baseline measured in this same run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py

from common import loaded, measure

ROOT = Path(__file__).resolve().parent.parent
DEMOCLI = [sys.executable, "-m", "democli"]


def sampled_frames(n: int) -> list[int]:
    """The frames validate's default level decodes of an n-frame camera (checks/cameras.py)."""
    import numpy as np

    from democli.checks.cameras import SAMPLE_FRAMES

    return np.unique(np.linspace(0, n - 1, min(n, SAMPLE_FRAMES)).round().astype(int)).tolist() if n else []


def baseline(folder: Path, deep: bool, sampled: bool = False) -> int:
    """Read what validate reads: every non-image array and the metadata; with deep, every image
    frame; with sampled, the frames the default level decodes of each camera."""
    n = 0
    for path in sorted(folder.glob("*.h5")):
        try:
            f = h5py.File(path, "r")
        except OSError:
            continue
        with f:
            _ = f.attrs.get("metadata")

            def visit(name, obj):
                if isinstance(obj, h5py.Dataset):
                    image = obj.ndim >= 3 and obj.dtype == "uint8"
                    if not image:
                        obj[()]
                    elif deep:
                        for i in range(0, obj.shape[0], 16):
                            obj[i : i + 16]
                    elif sampled:
                        for i in sampled_frames(obj.shape[0]):
                            obj[i : i + 1]

            try:
                f.visititems(visit)
            except (OSError, KeyError):
                pass
        n += 1
    return n


def run_democli(args: list[str]) -> tuple[float, float, float]:
    """Wall time, CPU time (driver and workers) and peak RSS (MB, summed over the process tree) of
    one democli run."""
    run = measure(DEMOCLI + args)
    return run["s"], run["cpu_s"], run["rss_mb"]


def stats(values: list[float]) -> str:
    return f"min {min(values):7.2f}  median {statistics.median(values):7.2f}  max {max(values):7.2f}"


def bench_size(n: int, repeats: int, work: Path, deep: bool = True) -> dict:
    folder = work / f"synth-{n}"
    if not folder.exists():
        t0 = time.perf_counter()
        subprocess.run(
            DEMOCLI
            + ["synth", str(folder), "--episodes", str(n), "--seed", "1", "--faults", "realistic", "--workers", "2"],
            check=True,
            env={**os.environ, "PYTHONPATH": str(ROOT / "src")},
        )
        print(f"  generated {n} episodes in {time.perf_counter() - t0:.1f} s", flush=True)
    baseline(folder, deep=True)  # warm the page cache for everyone (and read every image once)
    keys = ("baseline", "baseline-sampled") + (
        ("baseline-deep", "j0", "j1", "j2", "deep-j2") if deep else ("j0", "j1", "j2")
    )
    times: dict[str, list[float]] = {k: [] for k in keys}
    cpu: dict[str, list[float]] = {k: [] for k in keys}
    rss: dict[str, list[float]] = {k: [] for k in keys if not k.startswith("baseline")}
    load = [os.getloadavg()[0]]
    common = ["validate", str(folder), "--no-cache", "--report-format", "json"]
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        baseline(folder, deep=False)
        times["baseline"].append(time.perf_counter() - t0)
        cpu["baseline"].append(time.process_time() - c0)
        t0, c0 = time.perf_counter(), time.process_time()
        baseline(folder, deep=False, sampled=True)
        times["baseline-sampled"].append(time.perf_counter() - t0)
        cpu["baseline-sampled"].append(time.process_time() - c0)
        if deep:
            t0, c0 = time.perf_counter(), time.process_time()
            baseline(folder, deep=True)
            times["baseline-deep"].append(time.perf_counter() - t0)
            cpu["baseline-deep"].append(time.process_time() - c0)
        runs = [("j0", ["-j", "0"]), ("j1", ["-j", "1"]), ("j2", ["-j", "2"])]
        runs += [("deep-j2", ["-j", "2", "--deep"])] if deep else []
        for key, extra in runs:
            elapsed, spent, peak = run_democli(common + extra)
            times[key].append(elapsed)
            cpu[key].append(spent)
            rss[key].append(peak)
    load.append(os.getloadavg()[0])
    med = {k: statistics.median(v) for k, v in times.items()}
    cmed = {k: statistics.median(v) for k, v in cpu.items()}
    print(f"\n{n} episodes ({sum(p.stat().st_size for p in folder.glob('*.h5')) / 1e6:.0f} MB)")
    for key, values in times.items():
        eps = [n / v for v in values]
        line = f"  {key:<14} s: {stats(values)}   CPU s: {stats(cpu[key])}   episodes/s: {statistics.median(eps):8.1f}"
        if key in rss:
            line += f"   peak RSS MB: {stats(rss[key])}"
        print(line)
    ratios = {
        f"{run} / {base}": med[run] / med[base]
        for base in ("baseline", "baseline-sampled")
        for run in ("j0", "j1", "j2")
    }
    if deep:
        ratios["deep-j2 / baseline-deep"] = med["deep-j2"] / med["baseline-deep"]
    cpu_ratios = {k: cmed[k.split(" / ")[0]] / cmed[k.split(" / ")[1]] for k in ratios}
    for name, value in ratios.items():
        print(f"  ratio {name:<28} {value:5.2f}x wall  {cpu_ratios[name]:5.2f}x CPU")
    print(
        f"  1-minute load {load[0]:.1f} -> {load[1]:.1f} on {os.cpu_count()} cores"
        + ("  (UNDER LOAD: wall times are not quiet figures)" if loaded(load) else "")
    )
    return {
        "episodes": n,
        "times": times,
        "cpu_s": cpu,
        "rss_mb": rss,
        "ratios": ratios,
        "cpu_ratios": cpu_ratios,
        "load": load,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, nargs="+", default=[200, 2000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--work", type=Path, default=None, help="keep generated data here between runs")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    ap.add_argument("--deep-max", type=int, default=500, help="measure --deep only up to this many episodes")
    ap.add_argument("--quick", action="store_true", help="200 episodes, 2 repeats")
    args = ap.parse_args()
    if args.quick:
        args.episodes, args.repeats = [200], 2
    work = args.work or Path(tempfile.mkdtemp(prefix="democli-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    print(
        f"democli validate benchmark: {os.cpu_count()} cores, python {sys.version.split()[0]}, h5py {h5py.__version__}"
    )
    results = [bench_size(n, args.repeats, work, deep=n <= args.deep_max) for n in args.episodes]
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
