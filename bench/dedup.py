"""dedup at scale on action-only synthetic episodes, against all-pairs DTW measured in the same run.

Each size N is a folder of N HDF5 episodes holding only timestamps, actions, ee_pose and the
metadata (tests/dedup_data.py: the synthetic generator's motion without images): 94% distinct
episodes (hard negatives of each other: same task, other starts), 5% re-recordings of one of
them (-3..+5 frames of time shift, 0.002 action noise, 0.3 mm position noise), 1% exact copies.
For each size, in a fresh process: wall time, CPU time and peak memory (RSS and PSS summed over
the process tree, sampled by common.measure: the driver and its workers, not the generator) of
the whole report-only ``democli.pipeline.dedup.dedup`` (reading, fingerprints, candidates, DTW)
run in a child process of its own, candidate pairs per episode, recall of the injected near and exact duplicates, and false
findings (any pair not injected). At the smallest size, all-pairs DTW on the same sequences
is timed too and the ratio printed. The scaling exponent is log(t2/t1)/log(N2/N1) of the two
largest sizes (all-pairs is 2).

    PYTHONPATH=src:tests python bench/dedup.py [--sizes 1000,5000,20000] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "src"), str(ROOT / "tests"), str(ROOT / "bench")]

import numpy as np  # noqa: E402


def build(folder: Path, n: int, seed: int = 7) -> dict:
    from dedup_data import action_episode, rerecord, write_actions

    rng = np.random.default_rng(seed)
    near, exact = n // 20, n // 100
    base = n - near - exact
    truth = {}
    for i in range(base):
        ts, actions, pose, meta = action_episode(seed, i)
        write_actions(folder, f"ep_{i:06d}", ts, actions, meta, pose)
    for k in range(near):
        src = int(rng.integers(base))
        ts, actions, pose, meta = action_episode(seed, src)
        ts, actions, pose = rerecord(ts, actions, pose, rng, int(rng.integers(-3, 6)))
        write_actions(folder, f"near_{k:06d}", ts, actions, meta, pose)
        truth[f"near_{k:06d}"] = (f"ep_{src:06d}", "near")
    for k in range(exact):
        src = int(rng.integers(base))
        ts, actions, pose, meta = action_episode(seed, src)
        write_actions(folder, f"exact_{k:06d}", ts + 1000.0, actions, meta, pose)
        truth[f"exact_{k:06d}"] = (f"ep_{src:06d}", "exact")
    return truth


def run_dedup(folder: Path, workers: int) -> None:
    """The measured child: dedup's run on ``folder``, its findings and candidates as JSON."""
    from democli.pipeline import RunOptions
    from democli.pipeline.dedup import dedup

    result = dedup(folder, run=RunOptions(workers=workers, cache_dir=None))
    pairs = {p["episode"]: p["twin"] for p in result.report["dedup"]["pairs"]}
    print(json.dumps({"pairs": pairs, "candidates": result.candidates}))


def one(n: int, workers: int, baseline: bool) -> dict:
    from common import measure

    from democli.stages import dedup as stage

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "raw"
        folder.mkdir()
        t = time.perf_counter()
        truth = build(folder, n)
        build_s = time.perf_counter() - t
        stage.dtw_distance(np.zeros((3, 2)), np.zeros((3, 2)))  # numba's cache filled outside the timing
        cmd = [sys.executable, __file__, "--dedup", str(folder), "--workers", str(workers)]
        run = measure(cmd, ok=(0,), environ={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path[:2])})
        wall = run["s"]
        done = json.loads(run["stdout"])
        pairs = done["pairs"]
        # A copy whose source was copied twice may be paired with the other copy: also right.
        source = {c: o for c, (o, _) in truth.items()}

        def right(copy: str) -> bool:
            twin = pairs.get(copy)
            return twin is not None and source.get(twin, twin) == source[copy]

        near = [c for c, (_, k) in truth.items() if k == "near"]
        exact = [c for c, (_, k) in truth.items() if k == "exact"]
        false = [e for e, tw in pairs.items() if e not in truth or not right(e)]
        out = {
            "n": n,
            "build_s": round(build_s, 1),
            "wall_s": round(wall, 2),
            "cpu_s": round(run["cpu_s"], 2),
            "load": [round(x, 1) for x in run["load"]],
            "candidates_per_episode": round(done["candidates"] / n, 4),
            "near_recall": sum(map(right, near)) / max(1, len(near)),
            "exact_recall": sum(map(right, exact)) / max(1, len(exact)),
            "false_findings": len(false),
            "peak_rss_mb": round(run["rss_mb"], 1),
            "peak_pss_mb": round(run["pss_mb"], 1),
        }
        if baseline:
            from democli.formats import open_input

            inp = open_input(folder)
            seqs = [stage.dtw_sequence(inp.root, ref) for ref in inp.refs]
            t = time.perf_counter()
            for i in range(len(seqs)):
                for j in range(i + 1, len(seqs)):
                    stage.dtw_distance(seqs[i], seqs[j])
            out["all_pairs_dtw_s"] = round(time.perf_counter() - t, 2)
            out["all_pairs_over_dedup"] = round(out["all_pairs_dtw_s"] / wall, 2)
        return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", default="1000,5000,20000")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--baseline", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--dedup", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--quick", action="store_true", help="sizes 500,2000")
    args = parser.parse_args()
    if args.quick:
        args.sizes = "500,2000"
    if args.dedup is not None:
        run_dedup(args.dedup, args.workers)
        return
    if args.one is not None:
        print(json.dumps(one(args.one, args.workers, args.baseline)))
        return
    sizes = sorted(int(s) for s in args.sizes.split(","))
    rows = []
    for k, n in enumerate(sizes):
        cmd = [sys.executable, __file__, "--one", str(n), "--workers", str(args.workers)]
        if k == 0:
            cmd.append("--baseline")
        row = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
        rows.append(row)
        print(json.dumps(row), flush=True)
    if len(rows) >= 2:
        a, b = rows[-2], rows[-1]
        exponent = math.log(b["wall_s"] / a["wall_s"]) / math.log(b["n"] / a["n"])
        print(f"scaling exponent {a['n']} -> {b['n']}: {exponent:.2f} (all-pairs: 2.0)")
    if "all_pairs_over_dedup" in rows[0]:
        print(f"all-pairs DTW / dedup at N={rows[0]['n']}: {rows[0]['all_pairs_over_dedup']}x")


if __name__ == "__main__":
    main()
