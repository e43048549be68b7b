"""Reading speed of the foreign-layout readers against a plain baseline over the same bytes.

LeRobot: frames/s through the reader (every episode, every numeric array) against pyarrow
``read_table`` of the same data files. RLDS: frames/s through the reader (non-image arrays,
plus the JPEG bytes digested) against a raw TFRecord scan that checks CRCs and parses each
Example. Prints ratios (reader time / baseline time); the goal is at most 1.5.

    PYTHONPATH=src python bench/readers.py [--copies N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data"


def _best(fn, repeat: int = 3) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def bench_lerobot(path: Path) -> tuple[int, float, float]:
    import pyarrow.parquet as pq

    from democli.formats import open_input

    inp = open_input(path)
    files = sorted({inp.root / r.path for r in inp.refs})

    def baseline():
        for f in files:
            t = pq.read_table(f)
            for name in t.column_names:
                t.column(name).to_numpy() if not str(t.column(name).type).startswith(("list", "fixed")) else t.column(
                    name
                ).combine_chunks().flatten().to_numpy()

    frames = [0]

    def reader():
        from democli.formats import lerobot

        lerobot._TABLES.clear()  # the reader keeps one decoded file per process; start cold like the baseline
        lerobot._METAS.clear()
        frames[0] = 0
        for ref in inp.refs:
            with inp.open(ref) as ep:
                for p, info in ep.arrays.items():
                    if info.compression is None:
                        ep.read(p)
                frames[0] += ep.arrays["timestamps"].frames

    base, ours = _best(baseline), _best(reader)
    return frames[0], base, ours


def bench_rlds(path: Path) -> tuple[int, float, float]:
    from democli.formats import open_input, open_unit, units
    from democli.formats.protobuf import parse_example
    from democli.formats.tfrecord import iter_payloads

    inp = open_input(path)
    shards = sorted({inp.root / r.path for r in inp.refs})

    def baseline():
        for s in shards:
            for payload in iter_payloads(s):
                parse_example(payload)

    frames = [0]

    def reader():
        frames[0] = 0
        for unit in units(inp.refs):
            for ep in open_unit(inp.root, list(unit)):
                for p, info in ep.arrays.items():
                    if info.compression is None:
                        ep.read(p)
                    else:
                        ep.frame_digests(p)
                frames[0] += ep.arrays["actions/action"].frames

    base, ours = _best(baseline), _best(reader)
    return frames[0], base, ours


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="the same run: the shared samples are small")
    ap.parse_args()
    sys.path.insert(0, str(ROOT / "src"))
    rows = []
    for label, fn, rel in (
        ("lerobot v3.0", bench_lerobot, "lerobot/reachy2_apple_storage_v30"),
        ("lerobot v2.1", bench_lerobot, "lerobot/unitree_g1_inspire_v21"),
        ("rlds", bench_rlds, "rlds/bridge_debug"),
    ):
        path = DATA / rel
        if not path.exists():
            print(f"{label}: {path} not here, skipped")
            continue
        frames, base, ours = fn(path)
        rows.append((label, frames, frames / base, frames / ours, ours / base))
    print(f"{'format':14} {'frames':>7} {'baseline f/s':>13} {'reader f/s':>11} {'ratio':>6}")
    for label, frames, b, o, ratio in rows:
        print(f"{label:14} {frames:7d} {b:13.0f} {o:11.0f} {ratio:6.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
