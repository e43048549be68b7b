"""What a LeRobot folder declares next to what it holds: the facts the F2xx rules compare.

Gathered once by the driver when the input is listed. Frame counts come from the data
files' ``episode_index`` columns (no other column is read); shapes from the first data
file; statistics are recomputed on the first few episodes and compared with the declared
per-episode statistics and the global ``stats.json`` (min/max must bound the sample; the
frame count must equal the data's).
"""

from __future__ import annotations

import json
from pathlib import Path
from struct import error as struct_error

import numpy as np

from democli.formats.lerobot import (
    _TABLES,
    INDEX_COLUMNS,
    STATS_SAMPLE,
    Meta,
    _table,
    column_array,
    flat_names,
    frame_shape,
)

RTOL, ATOL = 1e-3, 1e-5  # statistics are stored in float32 by most writers


def _rows_per_episode(root: Path) -> tuple[dict[int, int], dict[str, str]]:
    import pyarrow.parquet as pq

    rows: dict[int, int] = {}
    unreadable: dict[str, str] = {}
    for f in sorted((root / "data").rglob("*.parquet")):
        rel = f.relative_to(root).as_posix()
        try:
            idx = pq.read_table(f, columns=["episode_index"], use_threads=False).column("episode_index").to_numpy()
        except Exception as exc:  # a corrupt file is reported, never a crash
            unreadable[rel] = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            continue
        values, counts = np.unique(idx, return_counts=True)
        for v, c in zip(values.tolist(), counts.tolist()):
            rows[int(v)] = rows.get(int(v), 0) + int(c)
    return rows, unreadable


def _split_range(text) -> tuple[int, int] | None:
    try:
        a, b = str(text).split(":")
        return int(a), int(b)
    except ValueError:
        return None


def _shapes(root: Path, meta: Meta, refs) -> list[dict]:
    problems = []
    for name, feature in sorted(meta.features.items()):
        declared = [int(s) for s in feature.get("shape", [])]
        if feature.get("dtype") == "video":
            info = feature.get("info") or {}
            hwc = [info.get("video.height"), info.get("video.width"), info.get("video.channels")]
            if all(hwc) and sorted(declared) != sorted(int(x) for x in hwc):
                problems.append({"feature": name, "message": f"{name} declares shape {declared} but its "
                                 f"video info says {hwc[0]}x{hwc[1]} with {hwc[2]} channels"})
            continue
        names = flat_names(feature.get("names"))
        if names is not None and declared and len(names) != declared[-1]:
            problems.append({"feature": name, "message": f"{name} declares {len(names)} names for "
                             f"shape {declared}"})
    if not refs:
        return problems
    first = root / refs[0].path
    if not first.is_file():
        return problems
    # The same decoded table the episodes of this file are then read from (one read, not two).
    table, _ = _table(first, sorted(set(meta.features) | set(INDEX_COLUMNS)))
    for name in table.column_names:
        if name not in meta.features or meta.features[name].get("dtype") in ("video", "image"):
            continue
        feature = meta.features[name]
        declared = tuple(int(s) for s in feature.get("shape", []))
        try:
            arr = column_array(table.column(name))
        except ValueError as exc:
            problems.append({"feature": name, "message": f"{name}: {exc}; declared shape {list(declared)}"})
            continue
        found = arr.shape[1:]
        if found != frame_shape(feature) and found != declared:
            problems.append({"feature": name, "message": f"{name} holds frames of shape {list(found)} in "
                             f"{refs[0].path}, info.json declares {list(declared)}"})
        want = feature.get("dtype")
        if want not in (None, "string", "image", "video") and str(arr.dtype) != want \
                and not (want == "bool" and arr.dtype == np.bool_):
            problems.append({"feature": name, "message": f"{name} is stored as {arr.dtype} in "
                             f"{refs[0].path}, info.json declares {want}"})
    return problems


def _episode_stats(root: Path, meta: Meta) -> dict[int, dict]:
    if meta.v3:
        out = {}
        for index, row in meta.episodes.items():
            stats: dict = {}
            for k, v in row.items():
                if k.startswith("stats/"):
                    _, feature, stat = k.split("/", 2)
                    stats.setdefault(feature, {})[stat] = v
            out[index] = stats
        return out
    path = root / "meta" / "episodes_stats.jsonl"
    if not path.is_file():
        return {}
    out = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip():
            row = json.loads(line)
            out[int(row["episode_index"])] = row.get("stats", {})
    return out


def _close(a, b) -> bool:
    try:
        a = np.asarray(a, dtype=np.float64).ravel()
        b = np.asarray(b, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        return False
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=RTOL, atol=ATOL, equal_nan=True))


def _stats(root: Path, meta: Meta, refs, total_rows: int) -> dict:
    from democli.formats.lerobot import LeRobotEpisode, canonical_name

    global_path = root / "meta" / "stats.json"
    per_episode = _episode_stats(root, meta)
    facts: dict = {"global": global_path.is_file(), "per_episode": bool(per_episode), "problems": []}
    glob = {}
    if global_path.is_file():
        try:
            glob = json.loads(global_path.read_text(encoding="utf-8"))
        except ValueError as exc:
            facts["problems"].append({"feature": None, "message": f"meta/stats.json is not JSON: {exc}"})
    numeric = [n for n, f in sorted(meta.features.items())
               if f.get("dtype") not in ("video", "image", "string") and n not in INDEX_COLUMNS]
    for name in numeric:
        count = (glob.get(name) or {}).get("count")
        if count is not None and int(np.ravel(count)[0]) != total_rows:
            facts["problems"].append({"feature": name, "message": f"meta/stats.json counts "
                                      f"{int(np.ravel(count)[0])} frames of {name}, the data holds {total_rows}"})
    for ref in refs[:STATS_SAMPLE]:
        index = int(ref.locator)
        if not (root / ref.path).is_file():
            continue
        episode = LeRobotEpisode(ref, root, meta)
        for name in numeric:
            path = canonical_name(name)
            if path not in episode.arrays:
                continue
            arr = episode.read(path).astype(np.float64)
            arr = arr.reshape(len(arr), -1)
            if not len(arr):
                continue
            found = {"min": arr.min(axis=0), "max": arr.max(axis=0), "mean": arr.mean(axis=0),
                     "std": arr.std(axis=0)}
            declared = (per_episode.get(index) or {}).get(name) or {}
            stale = [s for s in ("min", "max", "mean", "std") if s in declared and not _close(declared[s], found[s])]
            if stale:
                facts["problems"].append({"feature": name, "episode": ref.id, "message":
                                          f"declared {'/'.join(stale)} of {name} for {ref.id} differ from the "
                                          f"data (recomputed on {len(arr)} frames)"})
            g = glob.get(name) or {}
            tol = ATOL + RTOL * np.abs(found["max"])
            if "min" in g and np.asarray(g["min"], dtype=np.float64).ravel().shape == found["min"].shape \
                    and (np.asarray(g["min"], dtype=np.float64).ravel() > found["min"] + tol).any():
                facts["problems"].append({"feature": name, "episode": ref.id, "message":
                                          f"meta/stats.json min of {name} is above values in {ref.id}"})
            if "max" in g and np.asarray(g["max"], dtype=np.float64).ravel().shape == found["max"].shape \
                    and (np.asarray(g["max"], dtype=np.float64).ravel() < found["max"] - tol).any():
                facts["problems"].append({"feature": name, "episode": ref.id, "message":
                                          f"meta/stats.json max of {name} is below values in {ref.id}"})
    return facts


def _video_mismatches(root: Path, meta: Meta, refs, key: str, rows: dict[int, int], missing: set[str]) -> list[str]:
    """Videos whose frame count or duration (read from the MP4 boxes, not decoded) disagree with
    the episodes they are declared to hold."""
    from democli.formats.mp4 import Mp4Error, video_facts

    fps = float(meta.fps or 0)
    by_file: dict[str, list[int]] = {}
    for r in refs:
        by_file.setdefault(meta.video_rel(int(r.locator), key), []).append(int(r.locator))
    out = []
    for rel, indices in sorted(by_file.items()):
        if rel in missing:
            continue
        try:
            found = video_facts(root / rel)
        except (Mp4Error, OSError, struct_error) as exc:
            out.append(f"{rel}: cannot read its video track ({exc})")
            continue
        frames = sum(rows.get(i, 0) for i in indices)
        if meta.v3:
            ends = [float(meta.episodes.get(i, {}).get(f"videos/{key}/to_timestamp", 0.0)) for i in indices]
            if fps and ends and found.duration_s + 1.0 / fps < max(ends) - 1e-6:
                out.append(f"{rel}: video lasts {found.duration_s:.3f} s but episodes in it are declared up to "
                           f"{max(ends):.3f} s")
            elif found.frames < frames:
                out.append(f"{rel}: video has {found.frames} frames, its {len(indices)} episodes have {frames}")
        elif found.frames != frames:
            out.append(f"{rel}: video has {found.frames} frames, episode_{indices[0]:06d} has {frames}")
    return out


def gather(root: Path, meta: Meta, refs) -> dict:
    rows, unreadable = _rows_per_episode(root)
    info = meta.info
    video_keys = meta.video_keys()
    videos = {}
    for key in video_keys:
        declared = sorted({meta.video_rel(int(r.locator), key) for r in refs})
        missing = [rel for rel in declared if not (root / rel).is_file()]
        videos[key] = {"declared": len(declared), "missing": missing,
                       "mismatched": _video_mismatches(root, meta, refs, key, rows, set(missing))}
    lengths = []
    for index, ep in sorted(meta.episodes.items()):
        declared = ep.get("length")
        found = rows.get(index, 0)
        if declared is not None and int(declared) != found:
            lengths.append({"episode": f"episode_{index:06d}", "declared": int(declared), "found": found})
        if meta.v3 and "dataset_from_index" in ep and "dataset_to_index" in ep:
            span = int(ep["dataset_to_index"]) - int(ep["dataset_from_index"])
            if span != found:
                lengths.append({"episode": f"episode_{index:06d}", "declared": span, "found": found,
                                "what": "dataset_from_index:dataset_to_index"})
    total_rows = sum(rows.values())
    facts = {
        "format": "lerobot",
        "version": meta.version,
        "declared": {k: info.get(k) for k in ("total_episodes", "total_frames", "total_videos", "splits")},
        "found": {"episodes_meta": len(meta.episodes), "episodes_data": len(rows), "frames": total_rows,
                  "videos": len(refs) * len(video_keys) if not meta.v3 else
                  sum(v["declared"] for v in videos.values())},
        "episode_indices": sorted(set(meta.episodes) | set(rows)),
        "unreadable": unreadable,
        "lengths": lengths,
        "videos": videos,
        "shapes": _shapes(root, meta, refs),
        "stats": _stats(root, meta, refs, total_rows),
    }
    # The driver is done with the data: a decoded file left cached here would sit in its memory
    # for the whole run while the workers read their own copies.
    _TABLES.clear()
    import pyarrow as pa

    pa.default_memory_pool().release_unused()  # mimalloc keeps freed pages otherwise (~50 MB here)
    return facts
