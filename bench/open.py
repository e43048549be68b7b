"""What opening a canonical episode costs: CanonicalEpisode on every file of a `democli synth` folder.

Each measurement is its own process that opens and closes every episode ``--passes`` times (the
first pass is discarded: the page cache and HDF5's first touch) and prints its CPU time per
episode; with --against SRC the same runs alternate with an older democli's src/ first on the
path, so a change's before and after share the load. CPU time, not wall time, is compared: the
load average is printed beside it.

The same process also times dedup's worker function (``fingerprint``: open for the actions, read,
hash, signature) and the open it does (the actions alone where the reader can, else the whole
episode), so dedup's open share is a ratio of two figures of one process.

    python bench/open.py FOLDER [--against SRC] [--repeats 5] [--passes 3] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import cpu_model, env, loaded  # noqa: E402

PROBE = """
import sys, time
from pathlib import Path
import h5py
from democli.formats.canonical import CanonicalEpisode
from democli.formats.episode import EpisodeRef

def readable(f):
    try:
        h5py.File(f, "r").close()
        return True
    except OSError:
        return False

folder = Path(sys.argv[1])
files = [f for f in sorted(folder.glob("*.h5")) if readable(f)]
refs = [EpisodeRef(f.stem, f.name) for f in files]

def per_episode(fn):
    per = []
    for _ in range(int(sys.argv[2])):
        t = time.process_time()
        for ref, f in zip(refs, files):
            fn(ref, f)
        per.append((time.process_time() - t) / len(files))
    return min(per[1:]) * 1e3

try:  # dedup's own open, as its worker does it
    from democli.formats import open_groups
    def dedup_open(ref, f):
        open_groups(folder, ref, ("actions",)).close()
except ImportError:  # a democli before the actions-only open
    def dedup_open(ref, f):
        CanonicalEpisode(ref, f).close()

from democli.stages.dedup import FingerprintContext, fingerprint
ctx = FingerprintContext(str(folder), 0.01)
full = per_episode(lambda ref, f: CanonicalEpisode(ref, f).close())
opened = per_episode(dedup_open)
worker = per_episode(lambda ref, f: fingerprint(ctx, ref))
print(full, opened, worker, len(files))
"""


def run(folder: Path, passes: int, environ: dict) -> tuple[float, float, float, int]:
    """CPU ms an episode of the full open, of dedup's open and of dedup's worker, and the count."""
    out = subprocess.run(
        [sys.executable, "-c", PROBE, str(folder), str(passes)], env=environ, check=True, capture_output=True, text=True
    ).stdout.split()
    return float(out[0]), float(out[1]), float(out[2]), int(out[3])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", type=Path)
    ap.add_argument("--against", type=Path, default=None)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    trees = {"this": env()}
    if args.against:
        trees["against"] = env({"PYTHONPATH": str(args.against.resolve())})
    load = [os.getloadavg()[0]]
    ms: dict[str, list[float]] = {t: [] for t in trees}
    dedup_open: dict[str, list[float]] = {t: [] for t in trees}
    worker: dict[str, list[float]] = {t: [] for t in trees}
    n = 0
    for _ in range(args.repeats):
        for t, environ in trees.items():
            x, o, w, n = run(args.folder, args.passes, environ)
            ms[t].append(x)
            dedup_open[t].append(o)
            worker[t].append(w)
    load.append(os.getloadavg()[0])
    med = statistics.median
    out = {
        "episodes": n,
        "cpu": cpu_model(),
        "load": load,
        "under_load": loaded(load),
        "open_ms_cpu": {t: med(v) for t, v in ms.items()},
        "dedup_open_ms_cpu": {t: med(v) for t, v in dedup_open.items()},
        "dedup_worker_ms_cpu": {t: med(v) for t, v in worker.items()},
        # each run's open / worker, then the median: both figures come from one process
        "dedup_open_share": {t: med(o / w for o, w in zip(dedup_open[t], worker[t])) for t in trees},
        "all": {"open": ms, "dedup_open": dedup_open, "dedup_worker": worker},
    }
    print(
        f"opening {n} canonical episodes, {cpu_model()}, load {load[0]:.1f} -> {load[1]:.1f}"
        + (" UNDER LOAD" if out["under_load"] else "")
    )
    for t, v in ms.items():
        print(f"  {t}: {med(v):.3f} ms CPU an episode ({min(v):.3f}-{max(v):.3f})")
        print(
            f"  {t}: dedup's open {med(dedup_open[t]):.3f} ms of its worker's {med(worker[t]):.3f} ms CPU "
            f"an episode: share {out['dedup_open_share'][t]:.0%} (target at most a third)"
        )
    if args.against:
        out["this / against"] = out["open_ms_cpu"]["this"] / out["open_ms_cpu"]["against"]
        print(f"  this / against: {out['this / against']:.2f}x CPU")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
