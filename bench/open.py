"""What opening a canonical episode costs: CanonicalEpisode on every file of a `democli synth` folder.

Each measurement is its own process that opens and closes every episode ``--passes`` times (the
first pass is discarded: the page cache and HDF5's first touch) and prints its CPU time per
episode; with --against SRC the same runs alternate with an older democli's src/ first on the
path, so a change's before and after share the load. CPU time, not wall time, is compared: the
load average is printed beside it.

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

files = [f for f in sorted(Path(sys.argv[1]).glob("*.h5")) if readable(f)]
per = []
for _ in range(int(sys.argv[2])):
    t = time.process_time()
    for f in files:
        CanonicalEpisode(EpisodeRef(f.stem, f.name), f).close()
    per.append((time.process_time() - t) / len(files))
print(min(per[1:]) * 1e3, len(files))
"""


def run(folder: Path, passes: int, environ: dict) -> tuple[float, int]:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, str(folder), str(passes)], env=environ, check=True, capture_output=True, text=True
    ).stdout.split()
    return float(out[0]), int(out[1])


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
    n = 0
    for _ in range(args.repeats):
        for t, environ in trees.items():
            x, n = run(args.folder, args.passes, environ)
            ms[t].append(x)
    load.append(os.getloadavg()[0])
    out = {
        "episodes": n,
        "cpu": cpu_model(),
        "load": load,
        "under_load": loaded(load),
        "open_ms_cpu": {t: statistics.median(v) for t, v in ms.items()},
        "all": ms,
    }
    print(
        f"opening {n} canonical episodes, {cpu_model()}, load {load[0]:.1f} -> {load[1]:.1f}"
        + (" UNDER LOAD" if out["under_load"] else "")
    )
    for t, v in ms.items():
        print(f"  {t}: {statistics.median(v):.3f} ms CPU an episode ({min(v):.3f}-{max(v):.3f})")
    if args.against:
        out["this / against"] = out["open_ms_cpu"]["this"] / out["open_ms_cpu"]["against"]
        print(f"  this / against: {out['this / against']:.2f}x CPU")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
