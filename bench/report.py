"""Time and memory of `democli report` against a plain h5py loop reading the same arrays.

    python bench/report.py [--episodes 200 2000] [--workers 2] [--work DIR]

For each size: synthesises episodes with `democli synth` (7-D joints and pose, 6-D + 1-D
actions, two 96x96 cameras), runs validate, filter, split and normalize into versions, then
times, alternating so both see the same page cache:
  baseline   a plain h5py loop reading every array the report reads (timestamps, joints, pose,
             actions, the metadata attribute) and making a numpy histogram of each dimension
  democli    `democli report V -o report.html -j N` as a subprocess (figures and page included)
and samples the peak RSS of democli's process tree. Prints the ratio to the baseline measured in
this run, and the RSS at each size (set by the workers' episodes: it should not grow with N).
The issue's target: 2,000 episodes in under a minute on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np

from common import interleaved, measure

ROOT = Path(__file__).resolve().parent.parent
KEYS = ("timestamps", "observations/joint_positions", "observations/ee_pose", "actions/delta_ee", "actions/gripper")


def baseline(version: Path) -> None:
    for path in sorted((version / "episodes").glob("*.h5")):
        with h5py.File(path, "r") as f:
            json.loads(f.attrs["metadata"])
            for key in KEYS:
                x = f[key][()].astype(np.float64).reshape(len(f[key]), -1)
                for d in range(x.shape[1]):
                    np.histogram(x[:, d], bins=48)


def run_democli(version: Path, out: Path, workers: int) -> tuple[float, int]:
    """Wall time (s) and peak RSS (bytes) of the driver and its workers."""
    out.unlink(missing_ok=True)
    run = measure(
        [sys.executable, "-m", "democli", "report", str(version), "-o", str(out), "-j", str(workers)], ok=(0,)
    )
    return run["s"], int(run["rss_mb"] * 2**20)


def prepare(work: Path, n: int, workers: int) -> Path:
    """raw -> v1 validate -> v2 filter -> v3 split -> v4 normalize, made once per size."""
    from democli.pipeline import RunOptions
    from democli.pipeline.filter import filter_episodes
    from democli.pipeline.normalize import normalize
    from democli.pipeline.split import split
    from democli.pipeline.validate import validate

    raw, final = work / f"raw-{n}", work / f"v4-{n}"
    if final.exists():
        return final
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    subprocess.run(
        [sys.executable, "-m", "democli", "synth", str(raw), "-n", str(n), "-j", str(workers)],
        check=True,
        env=env,
        stdout=subprocess.DEVNULL,
    )
    run = RunOptions(workers=workers, cache_dir=None)
    validate(raw, out=work / f"v1-{n}", run=run)
    filter_episodes(work / f"v1-{n}", out=work / f"v2-{n}", run=run)
    split(work / f"v2-{n}", out=work / f"v3-{n}", run=run)
    normalize(work / f"v3-{n}", out=final, run=run)
    return final


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, nargs="+", default=[200, 2000])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT / "src"))

    work = args.work or Path(tempfile.mkdtemp(prefix="bench-report-"))
    rss_by_size = {}
    for n in args.episodes:
        version = prepare(work, n, args.workers)
        base, ours, peaks = interleaved(
            lambda v=version: baseline(v),
            lambda v=version, n=n: run_democli(v, work / f"report-{n}.html", args.workers),
            args.repeats,
        )
        rss_by_size[n] = max(peaks)
        size = (work / f"report-{n}.html").stat().st_size
        print(
            f"{n} episodes: baseline {min(base):.2f} s, democli report -j{args.workers} {min(ours):.2f} s, "
            f"ratio {min(ours) / min(base):.2f}; peak RSS {max(peaks) / 2**20:.0f} MB; "
            f"page {size / 1e6:.1f} MB (target: 2000 episodes under 60 s)"
        )
    sizes = sorted(rss_by_size)
    if len(sizes) > 1:
        lo, hi = rss_by_size[sizes[0]], rss_by_size[sizes[-1]]
        print(f"peak RSS {sizes[-1]} vs {sizes[0]} episodes: {hi / lo:.2f}x (bounded: should stay near 1x)")


if __name__ == "__main__":
    main()
