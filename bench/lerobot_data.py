"""LeRobot v3.0 datasets with known injected faults, written with pyarrow for the peer benchmarks.

    python bench/lerobot_data.py OUT --episodes 100 [--frames 300] [--seed 0]

Writes the layout lerobot 0.6.1 reads (the one democli's exporter writes: meta/info.json,
meta/stats.json, meta/tasks.parquet, meta/episodes/chunk-000/file-000.parquet,
data/chunk-000/file-NNN.parquet), 14-D observation.state (state[0:3] is the end effector
position in metres, the rest joint angles), 7-D action in [-1, 1], no images, 30 fps, plus
OUT/contract.yaml for democli and OUT/faults.json, the ground truth: which episode holds which
fault kind. Generating through ``democli synth`` + ``export`` would carry two cameras and
other dimensions; writing the files directly is also much faster.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

FPS = 30
STATE_DIM, ACTION_DIM = 14, 7
DATA_FILE_ROWS = 200_000  # about 25 MB per data file: several files at 2,000 episodes, as lerobot rolls them

# The fault kinds a LeRobot v3 dataset without images can hold, each with what it changes.
KINDS = {
    "nan": "NaN in one action value",
    "duplicate_timestamp": "one timestamp repeated (a tick recorded twice)",
    "dropped_frames": "12 frames missing mid-episode: the clock jumps 13 periods",
    "constant_dimension": "state[13] never varies in any episode (dataset level)",
    "out_of_range_action": "action[0] reaches 1.6 where the range is [-1, 1]",
    "near_duplicate": "a copy of another episode with 1e-4 noise",
    "saturation": "action[1] clipped at the bound 1.0 for 30% of the episode",
    "jerk": "a 3 cm one-frame spike in the end-effector position",
    "length_mismatch": "meta/episodes declares length one more than the data holds",
    "idle": "robot and commands frozen for 6 s mid-episode",
    "short_episode": "45 frames (1.5 s) where the others last 10 s",
}
PER_KIND = {100: 1}  # faulty episodes per kind; larger datasets get more


def clean_episode(rng: np.random.Generator, frames: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(frames) / FPS
    phase = rng.uniform(0, 2 * np.pi, STATE_DIM)
    freq = rng.uniform(0.05, 0.25, STATE_DIM)
    amp = rng.uniform(0.05, 0.6, STATE_DIM)
    state = amp * np.sin(2 * np.pi * freq * t[:, None] + phase)
    state[:, 0:3] = 0.4 + 0.05 * np.sin(2 * np.pi * freq[0:3] * t[:, None] + phase[0:3])  # metres
    state[:, 13] = 0.25
    action = 0.7 * np.sin(
        2 * np.pi * rng.uniform(0.05, 0.25, ACTION_DIM) * t[:, None] + rng.uniform(0, 2 * np.pi, ACTION_DIM)
    )
    return state.astype(np.float32), action.astype(np.float32)


def plan_faults(n: int, rng: np.random.Generator) -> dict[str, list[int]]:
    """Episode indices for each per-episode kind; disjoint, never episode 0 (the reference)."""
    per = 1 if n <= 100 else max(2, n // 400)
    kinds = [k for k in KINDS if k != "constant_dimension"]
    picks = rng.choice(np.arange(1, n), size=per * len(kinds), replace=False).tolist()
    return {k: sorted(picks[i * per : (i + 1) * per]) for i, k in enumerate(kinds)}


def build(out: Path, n: int, frames: int = 300, seed: int = 0, faults_on: bool = True) -> dict:
    """Write the dataset; ``faults_on=False`` gives the same data with no fault injected."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rng = np.random.default_rng(seed)
    faults = plan_faults(n, rng)
    if not faults_on:
        faults = {k: [] for k in faults}
    where = {i: k for k, idx in faults.items() for i in idx}
    dup_source = {i: (i - 1 if i - 1 not in where else 0) for i in faults["near_duplicate"]}
    (out / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    (out / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
    rows, start, file_index, file_rows = [], 0, 0, 0
    writer = None
    clean: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    sources = set(dup_source.values())
    all_state, all_action = [], []
    try:
        for ep in range(n):
            kind = where.get(ep)
            state, action = clean_episode(rng, 45 if kind == "short_episode" else frames)
            ts = np.arange(len(state), dtype=np.float64) / FPS
            if kind == "near_duplicate":
                s0, a0 = clean[dup_source[ep]]
                state = (s0 + rng.normal(0, 1e-4, s0.shape)).astype(np.float32)
                action = (a0 + rng.normal(0, 1e-4, a0.shape)).astype(np.float32)
                state[:, 13] = 0.25
                ts = np.arange(len(state), dtype=np.float64) / FPS
            elif kind == "nan":
                action[frames // 2, 3] = np.nan
            elif kind == "duplicate_timestamp":
                ts[frames // 2] = ts[frames // 2 - 1]
            elif kind == "dropped_frames":
                keep = np.r_[0 : frames // 2, frames // 2 + 12 : frames]
                state, action, ts = state[keep], action[keep], ts[keep]
            elif kind == "out_of_range_action":
                action[100:106, 0] = 1.6
            elif kind == "saturation":
                action[:, 1] = np.clip(action[:, 1] * 3.0, -1.0, 1.0)
                action[: int(0.3 * len(action)), 1] = 1.0
            elif kind == "jerk":
                state[150, 0:3] += 0.03
            elif kind == "idle":
                a, b = 60, 60 + 6 * FPS
                state[a:b] = state[a]
                action[a:b] = action[a]
            if ep in sources:
                clean[ep] = (state, action)
            m = len(state)
            table = pa.table(
                {
                    "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), STATE_DIM),
                    "action": pa.FixedSizeListArray.from_arrays(pa.array(action.reshape(-1)), ACTION_DIM),
                    "timestamp": pa.array(ts.astype(np.float32)),
                    "frame_index": pa.array(np.arange(m, dtype=np.int64)),
                    "episode_index": pa.array(np.full(m, ep, dtype=np.int64)),
                    "index": pa.array(np.arange(start, start + m, dtype=np.int64)),
                    "task_index": pa.array(np.full(m, ep % 2, dtype=np.int64)),
                }
            )
            if writer is None or file_rows + m > DATA_FILE_ROWS:
                if writer is not None:
                    writer.close()
                    file_index += 1
                writer = pq.ParquetWriter(out / "data" / "chunk-000" / f"file-{file_index:03d}.parquet", table.schema)
                file_rows = 0
            writer.write_table(table)
            file_rows += m
            row = {
                "episode_index": ep,
                "tasks": [TASKS[ep % 2]],
                "length": m + (1 if kind == "length_mismatch" else 0),
                "data/chunk_index": 0,
                "data/file_index": file_index,
                "dataset_from_index": start,
                "dataset_to_index": start + m,
            }
            for name, arr in (("observation.state", state), ("action", action)):
                row.update({f"stats/{name}/{k}": v for k, v in _stats(arr).items()})
            row["meta/episodes/chunk_index"] = 0
            row["meta/episodes/file_index"] = 0
            rows.append(row)
            all_state.append(state)
            all_action.append(action)
            start += m
    finally:
        if writer is not None:
            writer.close()
    pq.write_table(
        pa.table({k: pa.array([r[k] for r in rows]) for k in rows[0]}),
        out / "meta" / "episodes" / "chunk-000" / "file-000.parquet",
    )
    _write_tasks(out)
    feats = {
        "observation.state": {"dtype": "float32", "shape": [STATE_DIM], "names": [f"s{i}" for i in range(STATE_DIM)]},
        "action": {"dtype": "float32", "shape": [ACTION_DIM], "names": [f"a{i}" for i in range(ACTION_DIM)]},
    }
    for name, dtype in (
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ):
        feats[name] = {"dtype": dtype, "shape": [1], "names": None}
    info = {
        "codebase_version": "v3.0",
        "robot_type": "bench_arm",
        "total_episodes": n,
        "total_frames": start,
        "total_tasks": len(TASKS),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": FPS,
        "splits": {"train": f"0:{n}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
        "features": feats,
    }
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=2) + "\n")
    stats = {"observation.state": _stats(np.concatenate(all_state)), "action": _stats(np.concatenate(all_action))}
    (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=2) + "\n")
    (out / "contract.yaml").write_text(CONTRACT)
    truth = {
        "episodes": n,
        "frames": frames,
        "kinds": KINDS,
        "faults": {k: [f"episode_{i:06d}" for i in v] for k, v in faults.items()},
        "constant_dimension": "observation.state[13]",
        "near_duplicate_of": {f"episode_{i:06d}": f"episode_{j:06d}" for i, j in dup_source.items()},
    }
    (out / "faults.json").write_text(json.dumps(truth, indent=2, sort_keys=True) + "\n")
    return truth


TASKS = ["pick the cube", "stack the cups"]

# Ranges and quality thresholds democli needs to see range, saturation and jerk faults; the
# peers have no such declaration (lerobot-lint's profiles carry joint limits for known arms only).
CONTRACT = """\
contract: bench-lerobot
version: 1.0.0
control_hz: 30
duration_s: {min: 5.0, max: 30.0}
timestamps: {max_gap_periods: 2.0}
observations:
  state: {shape: [14], dtype: float32, range: [-3.2, 3.2]}
actions:
  action: {shape: [7], dtype: float32, range: [-1.0, 1.0], kind: continuous}
quality:
  position: ["state[0:3]"]
  max_pause_s: 3.0
  max_jerk: 50.0
  max_frame_drop: 0.02
  saturation_fraction: 0.05
"""


def _stats(arr: np.ndarray) -> dict:
    a = np.asarray(arr, dtype=np.float64)
    q = np.nanquantile(a, [0.01, 0.10, 0.50, 0.90, 0.99], axis=0)
    out = {
        "min": np.nanmin(a, axis=0),
        "max": np.nanmax(a, axis=0),
        "mean": np.nanmean(a, axis=0),
        "std": np.nanstd(a, axis=0),
        "q01": q[0],
        "q10": q[1],
        "q50": q[2],
        "q90": q[3],
        "q99": q[4],
    }
    res = {k: [float(x) for x in v] for k, v in out.items()}
    res["count"] = [int(len(a))]
    return res


def _write_tasks(out: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": "bench"},
        "pandas_version": "2.2.3",
    }
    table = pa.table(
        {"task_index": pa.array(np.arange(len(TASKS), dtype=np.int64)), "task": pa.array(TASKS, type=pa.string())}
    )
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(table, out / "meta" / "tasks.parquet")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--clean", action="store_true", help="inject no fault")
    args = ap.parse_args()
    truth = build(args.out, args.episodes, args.frames, args.seed, faults_on=not args.clean)
    print(json.dumps(truth["faults"], indent=1))


if __name__ == "__main__":
    main()
