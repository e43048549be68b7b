"""Time and memory of `democli normalize` against a plain h5py loop reading the same arrays.

    python bench/normalize.py [--episodes 500 2000] [--workers 2] [--work DIR]

For each size: synthesises episodes (7-D joints and pose, 6-D + 1-D actions, two 96x96
cameras), validates them into a version, then times, alternating so both see the same page cache:
  baseline   a plain h5py loop reading every normalised array plus the same 8 frames per camera
             that normalize samples, computing mean and std with numpy per episode
  democli    `democli normalize V --all-episodes -o OUT -j N` as a subprocess
and samples the peak RSS of democli's process tree. Prints the ratio to the baseline measured in
this run, and the RSS at each size (bounded by the workers' episodes: it should not grow with N).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np

from common import interleaved, measure

ROOT = Path(__file__).resolve().parent.parent
KEYS = ("observations/joint_positions", "observations/ee_pose", "actions/delta_ee")
CAMERAS = ("observations/image_wrist", "observations/image_external")


def baseline(version: Path) -> None:
    for path in sorted((version / "episodes").glob("*.h5")):
        with h5py.File(path, "r") as f:
            for key in KEYS:
                x = f[key][()].astype(np.float64)
                x.mean(axis=0), x.std(axis=0)
            for cam in CAMERAS:
                n = f[cam].shape[0]
                idx = np.unique(np.linspace(0, n - 1, min(8, n)).round().astype(int))
                x = np.stack([f[cam][int(i)] for i in idx]).reshape(-1, 3) / 255.0
                x.mean(axis=0), x.std(axis=0)


def run_democli(version: Path, out: Path, workers: int) -> tuple[float, int]:
    """Wall time (s) and peak RSS (bytes) of the driver and its workers."""
    shutil.rmtree(out, ignore_errors=True)
    run = measure(
        [
            sys.executable,
            "-m",
            "democli",
            "normalize",
            str(version),
            "--all-episodes",
            "-o",
            str(out),
            "-j",
            str(workers),
            "--report-format",
            "json",
        ],
        ok=(0,),
    )
    return run["s"], int(run["rss_mb"] * 2**20)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, nargs="+", default=[500, 2000])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--quick", action="store_true", help="200 episodes, 2 repeats")
    args = ap.parse_args()
    if args.quick:
        args.episodes, args.repeats = [200], 2
    sys.path.insert(0, str(ROOT / "src"))
    from democli.pipeline import RunOptions
    from democli.pipeline.validate import validate
    from democli.synth import synthesize

    work = args.work or Path(tempfile.mkdtemp(prefix="bench-normalize-"))
    rss_by_size = {}
    for n in args.episodes:
        raw, version = work / f"raw-{n}", work / f"v1-{n}"
        if not version.exists():
            synthesize(raw, episodes=n, seed=0, faults="none", workers=args.workers)
            validate(raw, out=version, run=RunOptions(workers=args.workers, cache_dir=None))
        base, ours, peaks = interleaved(
            lambda v=version: baseline(v),
            lambda v=version, n=n: run_democli(v, work / f"v2-{n}", args.workers),
            args.repeats,
        )
        rss_by_size[n] = max(peaks)
        print(
            f"{n} episodes: baseline {min(base):.2f} s, democli -j{args.workers} {min(ours):.2f} s, "
            f"ratio {min(ours) / min(base):.2f} (target <= 1.5); peak RSS {max(peaks) / 2**20:.0f} MB"
        )
    sizes = sorted(rss_by_size)
    if len(sizes) > 1:
        lo, hi = rss_by_size[sizes[0]], rss_by_size[sizes[-1]]
        print(f"peak RSS {sizes[-1]} vs {sizes[0]} episodes: {hi / lo:.2f}x (target within 1.10x)")


if __name__ == "__main__":
    main()
