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

from democli.errors import JSON_LIMIT
from democli.safepath import h5_source, read_regular, walk_files
from democli.formats.lerobot.episode import LeRobotEpisode
from democli.formats.lerobot.meta import INDEX_COLUMNS, JSONL_LIMIT, Meta, canonical_name, flat_names, frame_shape
from democli.formats.lerobot.parquet import (
    _TABLES,
    ParquetUnreadable,
    _parquet_file,
    _table,
    close_files,
    column_array,
    read_parquet,
    unpresentable,
)
from democli.formats.lerobot.paths import LinkOut

STATS_SAMPLE = 5  # episodes whose statistics are recomputed from the data
RTOL, ATOL = 1e-3, 1e-5  # statistics are stored in float32 by most writers


def _rows_per_episode(root: Path) -> tuple[dict[int, int], dict[str, str]]:
    rows: dict[int, int] = {}
    unreadable: dict[str, str] = {}
    # the shared listing: a data file that is a link out of the folder is F108's, never read here
    for rel in (r for r in walk_files(root, root / "data")[0] if r.endswith(".parquet")):
        f = root / rel
        try:
            table = read_parquet(f, ["episode_index"], schema_filter=True)
            if not table.num_columns:
                raise ParquetUnreadable("it has no episode_index column")
            idx = column_array(table.column("episode_index"))
        except (ParquetUnreadable, ValueError) as exc:  # reported, never a crash
            unreadable[rel] = str(exc)
            continue
        if idx.ndim != 1 or idx.dtype.kind not in "iuf":
            unreadable[rel] = f"its episode_index column holds {idx.dtype} values, not episode indices"
            continue
        if idx.dtype.kind == "f":
            idx = idx[np.isfinite(idx)]
            idx = idx[idx == np.round(idx)].astype(np.int64)
        values, counts = np.unique(idx, return_counts=True)
        for v, c in zip(values.tolist(), counts.tolist()):
            rows[int(v)] = rows.get(int(v), 0) + int(c)
    return rows, unreadable


def _shapes(root: Path, meta: Meta, refs) -> list[dict]:
    problems = []
    for name, feature in sorted(meta.features.items()):
        declared = [int(s) for s in feature.get("shape", [])]
        if feature.get("dtype") == "video":
            info = feature.get("info") or {}
            hwc = [info.get("video.height"), info.get("video.width"), info.get("video.channels")]
            if all(hwc) and sorted(declared) != sorted(int(x) for x in hwc):
                problems.append(
                    {
                        "feature": name,
                        "message": f"{name} declares shape {declared} but its "
                        f"video info says {hwc[0]}x{hwc[1]} with {hwc[2]} channels",
                    }
                )
            continue
        names = flat_names(feature.get("names"))
        if names is not None and declared and len(names) != declared[-1]:
            problems.append({"feature": name, "message": f"{name} declares {len(names)} names for shape {declared}"})
    if not refs:
        return problems
    first = root / refs[0].path
    try:
        # The same decoded table the episodes of this file are then read from (one read, not two).
        table, _ = _table(first, sorted(set(meta.features) | set(INDEX_COLUMNS)), int(refs[0].locator))
    except ParquetUnreadable:  # each of its episodes gets F101 from the worker that opens it
        return problems
    for name, feature in sorted(meta.features.items()):
        if feature.get("dtype") != "video" and name not in table.column_names:
            problems.append(
                {"feature": name, "message": f"{name} is declared in info.json but {refs[0].path} has no such column"}
            )
    for name in table.column_names if table.num_rows else ():  # no rows: no stored shape to compare
        if name not in meta.features or meta.features[name].get("dtype") in ("video", "image"):
            continue
        feature = meta.features[name]
        declared = tuple(int(s) for s in feature.get("shape", []))
        problem = unpresentable(table.column(name), feature)
        if problem:
            problems.append({"feature": name, "message": f"{name} in {refs[0].path} {problem}"})
            continue
        try:
            arr = column_array(table.column(name))
        except ValueError as exc:
            problems.append({"feature": name, "message": f"{name}: {exc}; declared shape {list(declared)}"})
            continue
        found = arr.shape[1:]
        if found != frame_shape(feature) and found != declared:
            problems.append(
                {
                    "feature": name,
                    "message": f"{name} holds frames of shape {list(found)} in "
                    f"{refs[0].path}, info.json declares {list(declared)}",
                }
            )
        want = feature.get("dtype")
        if (
            want not in (None, "string", "image", "video")
            and str(arr.dtype) != want
            and not (want == "bool" and arr.dtype == np.bool_)
        ):
            problems.append(
                {
                    "feature": name,
                    "message": f"{name} is stored as {arr.dtype} in {refs[0].path}, info.json declares {want}",
                }
            )
    return problems


def _episode_stats(root: Path, meta: Meta, wanted: set[int]) -> tuple[dict[int, dict], bool]:
    """The declared per-episode statistics of the ``wanted`` episodes (the recomputed sample),
    and whether the dataset declares per-episode statistics at all.

    Only the sample's rows are kept: the statistics columns of 2,000 v3.0 episodes are ~40 MB
    as Python objects, which is why ``Meta`` does not load them either.
    """
    import pyarrow as pa

    out: dict[int, dict] = {}
    if meta.v3:
        for f in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
            try:
                names = [n for n in _parquet_file(f).schema_arrow.names if n.startswith("stats/")]
                table = read_parquet(f, ["episode_index"] + names, schema_filter=True)
            except ParquetUnreadable:
                continue  # Meta read it already; a file replaced since is the worker's F101
            if "episode_index" not in table.column_names:
                continue
            keep = [i for i, v in enumerate(table.column("episode_index").to_pylist()) if v in wanted]
            for row in table.take(pa.array(keep, pa.int64())).to_pylist():
                stats: dict = {}
                for k, v in row.items():
                    parts = k.split("/", 2)
                    if parts[0] == "stats" and len(parts) == 3:
                        stats.setdefault(parts[1], {})[parts[2]] = v
                out[int(row["episode_index"])] = stats
        close_files()
        return out, bool(meta.episodes)
    path = root / "meta" / "episodes_stats.jsonl"
    if not path.is_file():
        return {}, False
    declared = False
    # the one regular-file read (a FIFO here blocked for ever): exit 2 naming it otherwise
    text = read_regular(path, JSONL_LIMIT, follow_symlinks=True, what="LeRobot metadata file")
    for line in text.decode("utf-8", errors="replace").splitlines():
        try:
            row = json.loads(line) if line.strip() else None
            if isinstance(row, dict) and isinstance(row.get("stats"), dict):
                declared = True
                if int(row["episode_index"]) in wanted:
                    out[int(row["episode_index"])] = row["stats"]
        except (ValueError, TypeError, KeyError):
            continue  # a damaged line: its episode counts as declaring no statistics (F205 compares)
    return out, declared


NOISE_ULPS = 64  # float rounding a writer's statistics may carry, in units of eps x the dimension's magnitude


def stats_tolerance(arr: np.ndarray, dtype) -> dict[str, np.ndarray]:
    """Per statistic and dimension, how far a declared value may lie from the recomputed one and
    still be the same, scaled to the dimension's magnitude and the column's dtype (its machine
    epsilon, float32's at the finest: most writers compute in float32). min, max and mean: ATOL
    plus NOISE_ULPS epsilons times the magnitude. std also allows the cancellation of a writer
    that takes sqrt(E[x²] - E[x]²) in float32: sqrt(NOISE_ULPS x eps) times the magnitude. On the
    dobot sample's near-constant joint (std 4.1e-4 at -1.59) that writer is off by 1.1e-3, which
    is float32 noise, not staleness; a stale statistic is off by the order of the spread."""
    kind = np.dtype(dtype)
    eps = max(float(np.finfo(kind).eps) if kind.kind == "f" else 0.0, float(np.finfo(np.float32).eps))
    scale = np.max(np.abs(arr), axis=0)
    base = ATOL + NOISE_ULPS * eps * scale
    return {"min": base, "max": base, "mean": base, "std": base + np.sqrt(NOISE_ULPS * eps) * scale}


def _close(a, b, tol: np.ndarray | float = ATOL) -> bool:
    try:
        a = np.asarray(a, dtype=np.float64).ravel()
        b = np.asarray(b, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        return False
    if a.shape != b.shape:
        return False
    tol = np.asarray(tol, dtype=np.float64).ravel()
    if tol.size not in (1, b.size):
        tol = np.asarray([ATOL])
    with np.errstate(invalid="ignore"):
        ok = (np.abs(a - b) <= tol) | (np.isnan(a) & np.isnan(b))
    return bool(ok.all())


def _stats(root: Path, meta: Meta, refs, total_rows: int | None) -> dict:
    global_path = root / "meta" / "stats.json"
    per_episode, declared_any = _episode_stats(root, meta, {int(r.locator) for r in refs[:STATS_SAMPLE]})
    facts: dict = {"global": global_path.is_file(), "per_episode": declared_any, "problems": []}
    glob = {}
    if global_path.is_file():
        try:
            glob = json.loads(read_regular(global_path, JSON_LIMIT, follow_symlinks=True, what="LeRobot metadata file"))
        except ValueError as exc:
            facts["problems"].append({"feature": None, "message": f"meta/stats.json is not JSON: {exc}"})
        if not isinstance(glob, dict):
            facts["problems"].append(
                {"feature": None, "message": "meta/stats.json is not an object of feature name -> statistics"}
            )
            glob = {}
    glob = {k: v for k, v in glob.items() if isinstance(v, dict)}
    numeric = [
        n
        for n, f in sorted(meta.features.items())
        if f.get("dtype") not in ("video", "image", "string") and n not in INDEX_COLUMNS
    ]
    # Statistics over a declared subset (info.json stats_cover: democli's train-only export) count that
    # subset's frames and bound its episodes; a copy other tools re-counted over all rows passes too.
    cover = _cover(meta.info)
    for name in numeric:
        count = (glob.get(name) or {}).get("count")
        counted = _first_number(count)
        if total_rows is None:  # episodes left out with no declared length: nothing to count against
            continue
        if count is not None and counted != total_rows and not (cover and counted == cover[2]):
            facts["problems"].append(
                {
                    "feature": name,
                    "message": f"meta/stats.json counts "
                    f"{counted if counted is not None else repr(count)} frames of {name}, "
                    f"the data holds {total_rows}"
                    + (f" ({cover[2]} in the episodes info.json stats_cover names)" if cover else ""),
                }
            )
    for ref in refs[:STATS_SAMPLE]:
        index = int(ref.locator)
        try:
            episode = LeRobotEpisode(ref, root, meta)
        except MemoryError:
            raise
        except Exception:  # the worker opening it reports the same failure as F101
            continue
        for name in numeric:
            path = canonical_name(name)
            if path not in episode.arrays or np.dtype(episode.arrays[path].dtype).kind not in "biuf":
                continue
            stored = episode.read(path)
            arr = stored.astype(np.float64)
            if not len(arr):
                continue
            arr = arr.reshape(len(arr), -1)
            noise = stats_tolerance(arr, stored.dtype)
            found = {"min": arr.min(axis=0), "max": arr.max(axis=0), "mean": arr.mean(axis=0), "std": arr.std(axis=0)}
            declared = (per_episode.get(index) or {}).get(name) or {}
            stale = [
                s
                for s in ("min", "max", "mean", "std")
                if s in declared and not _close(declared[s], found[s], noise[s])
            ]
            if stale:
                facts["problems"].append(
                    {
                        "feature": name,
                        "episode": ref.id,
                        "message": f"declared {'/'.join(stale)} of {name} for {ref.id} differ from the "
                        f"data (recomputed on {len(arr)} frames)",
                    }
                )
            g = {} if cover and not cover[0] <= index < cover[1] else glob.get(name) or {}
            tol = noise["max"] + RTOL * np.abs(found["max"])
            g_min, g_max = _numbers(g.get("min")), _numbers(g.get("max"))
            if g_min is not None and g_min.shape == found["min"].shape and (g_min > found["min"] + tol).any():
                facts["problems"].append(
                    {
                        "feature": name,
                        "episode": ref.id,
                        "message": f"meta/stats.json min of {name} is above values in {ref.id}",
                    }
                )
            if g_max is not None and g_max.shape == found["max"].shape and (g_max < found["max"] - tol).any():
                facts["problems"].append(
                    {
                        "feature": name,
                        "episode": ref.id,
                        "message": f"meta/stats.json max of {name} is below values in {ref.id}",
                    }
                )
    return facts


def _cover(info: dict) -> tuple[int, int, int] | None:
    """info.json ``stats_cover`` (``{"split", "episode_index": [lo, hi], "frames"}``): the episodes
    ``meta/stats.json`` was computed on, when it is not all of them. None when absent or malformed."""
    c = info.get("stats_cover")
    try:
        lo, hi = (int(x) for x in c["episode_index"])
        return lo, hi, int(c["frames"])
    except (TypeError, KeyError, ValueError):
        return None


def _numbers(value) -> np.ndarray | None:
    """A declared statistic as a flat float array, or None when it is not numbers."""
    if value is None:
        return None
    try:
        return np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        return None


def _first_number(value) -> int | None:
    arr = _numbers(value)
    if arr is None or not arr.size or not np.isfinite(arr[0]):
        return None
    return int(arr[0])


def _count(value) -> int | None:
    """An episode metadata count (length, row index), or None when it is not a whole number."""
    try:
        f = float(value)
    except (TypeError, ValueError, OverflowError):
        return None
    return int(f) if np.isfinite(f) and f.is_integer() else None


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
            ends = [
                e
                for e in (_numbers(meta.episodes.get(i, {}).get(f"videos/{key}/to_timestamp", 0.0)) for i in indices)
                if e is not None and e.size == 1
            ]
            ends = [float(e[0]) for e in ends]
            if fps and ends and found.duration_s + 1.0 / fps < max(ends) - 1e-6:
                out.append(
                    f"{rel}: video lasts {found.duration_s:.3f} s but episodes in it are declared up to "
                    f"{max(ends):.3f} s"
                )
            elif found.frames < frames:
                out.append(f"{rel}: video has {found.frames} frames, its {len(indices)} episodes have {frames}")
        elif found.frames != frames:
            out.append(f"{rel}: video has {found.frames} frames, episode_{indices[0]:06d} has {frames}")
    return out


REQUIRED_COLUMNS = ("index", "frame_index", "task_index")  # lerobot indexes, orders and labels rows by them
SCHEMA_SAMPLE = 8  # data files whose schema is read for the column checks (a v2.1 dataset has one per episode)
V3_PLACEHOLDERS = ("{chunk_index", "{file_index")


def _layout(root: Path, meta: Meta, refs) -> dict:
    """What LeRobot's loader needs of the layout: templates its version can format, the columns
    it indexes by, v2.1's per-episode statistics, and no stray pandas index column."""
    import pyarrow.parquet as pq

    templates = []
    if not meta.v3:
        for key in ("data_path", "video_path"):
            t = meta.info.get(key)
            if isinstance(t, str) and any(p in t for p in V3_PLACEHOLDERS):
                templates.append({"key": key, "template": t})
    missing: dict[str, list[str]] = {}
    stray: list[str] = []
    files = sorted({r.path for r in refs})
    for rel in files[:SCHEMA_SAMPLE]:
        try:
            with h5_source(root / rel) as name:  # a FIFO or device is refused, never opened
                names = set(pq.read_schema(name).names)
        except Exception:  # unreadable files are F101/F203's; this check only reads schemas
            continue
        for col in REQUIRED_COLUMNS:
            if col not in names and col not in meta.features:  # a declared one is F204's
                missing.setdefault(col, []).append(rel)
        if "__index_level_0__" in names:
            stray.append(rel)
    return {
        "templates": templates,
        "missing_columns": missing,
        "stray_index": stray,
        "schemas_read": min(len(files), SCHEMA_SAMPLE),
        "data_files": len(files),
        "episodes_stats_missing": (
            not meta.v3
            and (root / "meta" / "episodes.jsonl").is_file()
            and not (root / "meta" / "episodes_stats.jsonl").is_file()
        ),
    }


def _unread(meta: Meta, rows: dict[int, int], left_out: tuple[int, ...] | None) -> dict:
    """The episodes left out as F108 whose rows were not read (their data file leads out of the
    folder), counted at the length their metadata declares: the declared totals are compared with
    the rows read plus these, never with rows that were not read. ``frames`` is None when a length
    is not declared (or, for data files listed without episode metadata, the episodes are unknown):
    the frame totals are then not compared at all."""
    if left_out is None:
        return {"episodes": None, "frames": None}
    unread = sorted(i for i in set(left_out) if i not in rows)
    lengths = [_count(meta.episodes.get(i, {}).get("length")) for i in unread]
    return {"episodes": len(unread), "frames": None if None in lengths else sum(lengths), "indices": unread}


def _video_rel(meta: Meta, index: int, key: str) -> str:
    """An episode's video file as its metadata names it, a link out of the folder or not."""
    try:
        return meta.video_rel(index, key)
    except LinkOut as exc:
        return exc.rel


def gather(root: Path, meta: Meta, refs, left_out: tuple[int, ...] | None = ()) -> dict:
    """The facts the F2xx rules compare. ``left_out``: the episode indices the listing left out as
    F108 (None when data files leading out hold episodes no metadata names)."""
    rows, unreadable = _rows_per_episode(root)
    unread = _unread(meta, rows, left_out)
    skipped = set(unread.get("indices", ()))
    info = meta.info
    video_keys = meta.video_keys()
    videos = {}
    for key in video_keys:
        declared = sorted({meta.video_rel(int(r.locator), key) for r in refs})
        # a left-out episode's video is declared all the same (total_videos counts it), never opened
        counted = {_video_rel(meta, i, key) for i in (left_out or ())} | set(declared)
        missing = [rel for rel in declared if not (root / rel).is_file()]
        videos[key] = {
            "declared": len(counted),
            "missing": missing,
            "mismatched": _video_mismatches(root, meta, refs, key, rows, set(missing)),
        }
    lengths = []
    for index, ep in sorted(meta.episodes.items()):
        if index in skipped:  # its rows were never read: nothing to compare its length with
            continue
        declared = ep.get("length")
        found = rows.get(index, 0)
        if declared is not None and _count(declared) != found:
            lengths.append(
                {
                    "episode": f"episode_{index:06d}",
                    "found": found,
                    "declared": _count(declared) if _count(declared) is not None else repr(declared),
                }
            )
        if meta.v3 and "dataset_from_index" in ep and "dataset_to_index" in ep:
            a, b = _count(ep["dataset_from_index"]), _count(ep["dataset_to_index"])
            span = (
                b - a if a is not None and b is not None else f"{ep['dataset_from_index']!r}:{ep['dataset_to_index']!r}"
            )
            if span != found:
                lengths.append(
                    {
                        "episode": f"episode_{index:06d}",
                        "declared": span,
                        "found": found,
                        "what": "dataset_from_index:dataset_to_index",
                    }
                )
    total_rows = sum(rows.values())
    # what the declared totals are compared with: the rows read, and the unread episodes as declared
    counted_rows = None if unread["frames"] is None else total_rows + unread["frames"]
    counted_episodes = None if unread["episodes"] is None else len(rows) + unread["episodes"]
    listed_episodes = len(refs) + len(left_out) if left_out is not None else None
    listed = {r.path for r in refs}
    facts = {
        "format": "lerobot",
        "version": meta.version,
        "declared": {k: info.get(k) for k in ("total_episodes", "total_frames", "total_videos", "splits")},
        "found": {
            "episodes_meta": len(meta.episodes),
            "episodes_data": counted_episodes,
            "frames": counted_rows,
            "videos": (
                sum(v["declared"] for v in videos.values())
                if meta.v3
                else None
                if listed_episodes is None
                else listed_episodes * len(video_keys)
            ),
        },
        # episodes left out as F108 whose rows were not read; the totals count them as declared
        "unread": {k: v for k, v in unread.items() if k != "indices"},
        "episode_indices": sorted(set(meta.episodes) | set(rows)),
        "unreadable": unreadable,
        # An unreadable file no listed episode points to is seen by no worker: format_level says it.
        "unreadable_unlisted": {rel: why for rel, why in unreadable.items() if rel not in listed},
        "lengths": lengths,
        "videos": videos,
        "shapes": _shapes(root, meta, refs),
        "stats": _stats(root, meta, refs, counted_rows),
        "layout": _layout(root, meta, refs),
        # fps 0, negative, NaN or Inf (F216): kept as its spelling, since NaN is no JSON
        "fps_invalid": None if info.get("fps") is None or meta.fps is not None else repr(info.get("fps")),
    }
    # The driver is done with the data: a decoded file left cached here would sit in its memory
    # for the whole run while the workers read their own copies.
    _TABLES.clear()
    close_files()
    import pyarrow as pa

    pa.default_memory_pool().release_unused()  # mimalloc keeps freed pages otherwise (~50 MB here)
    return facts
