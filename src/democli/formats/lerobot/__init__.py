"""LeRobot datasets, v2.1 and v3.0, read with pyarrow alone (no lerobot, no torch).

v3.0: ``meta/info.json``, ``meta/episodes/chunk-*/file-*.parquet`` (one row per episode: its
data file, row range, video files and time ranges, per-episode stats), data in
``data/chunk-*/file-*.parquet`` holding many episodes, ``meta/tasks.parquet``,
``meta/stats.json``. v2.1: one parquet per episode, ``meta/episodes.jsonl``,
``meta/episodes_stats.jsonl``, ``meta/tasks.jsonl``.

Episodes are ``episode_NNNNNN`` with the episode index as locator. Features are presented as
``observation.<x>`` -> ``observations/<x>``, ``action`` -> ``actions/action``, ``action.<x>``
-> ``actions/<x>``, ``next.reward``/``next.done``/``next.success`` -> ``steps/<signal>``, other
per-frame features -> ``observations/<name>``; ``timestamp``
becomes the control clock. Native names are LeRobot's feature names (``source:
observation.state[0:7]``). Video features are checked for presence, not decoded: a present
video is listed with its declared frame shape (height × width × channels), a missing one is
blocked, and F203 reports it once per feature. ``list_lerobot`` also gathers the facts the
F2xx rules compare (totals, splits, declared shapes, videos, statistics on a sample).

The package, by concern: ``paths`` (the path templates, shared with the LeRobot exporter),
``meta`` (info.json, episode and task metadata), ``parquet`` (data files, row groups, columns),
``episode`` (``LeRobotEpisode``), ``facts`` (what the F2xx rules compare); this module lists a
folder and registers the reader.
"""

from __future__ import annotations

from pathlib import Path

from democli.errors import InputError
from democli.safepath import walk_files
from democli.formats.episode import EpisodeRef
from democli.formats.lerobot.episode import LeRobotEpisode, open_lerobot
from democli.formats.lerobot.facts import STATS_SAMPLE, gather
from democli.formats.lerobot.meta import (
    INDEX_COLUMNS,
    JSONL_LIMIT,
    _METAS as _METAS,
    Meta,
    _meta,
    canonical_name,
    flat_names,
    frame_shape,
    valid_fps,
)
from democli.formats.lerobot.parquet import (
    _TABLES as _TABLES,
    WINDOW_ROWS,
    ParquetUnreadable,
    close_files,
    column_array,
    read_parquet,
    unpresentable,
)
from democli.formats.lerobot.paths import DATA_PATH, TEMPLATE_FIELDS, VIDEO_PATH, LinkOut, dataset_root

__all__ = [
    "DATA_PATH",
    "INDEX_COLUMNS",
    "JSONL_LIMIT",
    "READER",
    "STATS_SAMPLE",
    "TEMPLATE_FIELDS",
    "VIDEO_PATH",
    "LeRobotEpisode",
    "LinkOut",
    "Meta",
    "ParquetUnreadable",
    "canonical_name",
    "close_files",
    "column_array",
    "dataset_root",
    "episode_videos",
    "flat_names",
    "frame_shape",
    "list_lerobot",
    "open_lerobot",
    "read_parquet",
    "unpresentable",
    "valid_fps",
    "video_files",
]


def list_lerobot(path: Path, one_file: bool):
    from democli.formats import Listing

    meta = Meta(path)
    refs, missing, outside = [], {}, []
    left_out: list[int] | None = []
    present: dict[str, bool] = {}  # thousands of v3.0 episodes share a few data files: one stat each
    for index in sorted(meta.episodes):
        try:
            rel = meta.data_rel(index)
            for key in meta.video_keys():
                meta.video_rel(index, key)
        except LinkOut as exc:  # never read, hashed or carried: F108 names the file
            outside.append((f"episode_{index:06d}", exc.rel))
            left_out.append(index)
            continue
        if rel not in present:
            present[rel] = (path / rel).is_file()
        ref = EpisodeRef(f"episode_{index:06d}", rel, str(index), "lerobot")
        if present[rel]:
            refs.append(ref)
        else:  # nothing to open: F203 names the file once, not one F101 per episode
            missing.setdefault(rel, []).append(ref.id)
    if not refs and not missing and not outside:
        # no episode metadata: fall back to what the data files hold
        refs, outside = _refs_from_data(path)
        left_out = None if outside else []  # a data file's episodes no metadata names: unknown
    support = tuple(
        sorted(
            [p.relative_to(path).as_posix() for p in (path / "meta").rglob("*") if p.is_file()]
            + video_files(path, meta, refs)
        )
    )
    facts = gather(path, meta, refs, None if left_out is None else tuple(left_out))
    facts["data_missing"] = {rel: ids for rel, ids in sorted(missing.items())}
    return Listing(tuple(refs), support, facts, outside_links=tuple(outside))


def video_files(path: Path, meta: Meta, refs) -> list[str]:
    """The present video files the listed episodes' cameras live in: carried into a version's
    sources/ beside the parquet and meta/, so a video-backed camera reads there as it does here.
    A missing one is F-level (the reader blocks the key and names the file)."""
    found: dict[str, bool] = {}
    for ref in refs:
        for key in meta.video_keys():
            try:
                rel = meta.video_rel(int(ref.locator), key)
            except (KeyError, ValueError, IndexError, InputError):
                continue
            if rel and rel not in found:
                found[rel] = (path / rel).is_file()
    return [rel for rel, present in found.items() if present]


def _refs_from_data(path: Path) -> tuple[list[EpisodeRef], list[tuple[str, str]]]:
    """The episodes the data files hold, and (id, file) of each data file that is a link out of
    the folder (not read, so its episodes are unknown: the file's own id stands for them)."""
    from democli.formats import episode_id

    refs = []
    files, outside = walk_files(path, path / "data")
    for f in (path / rel for rel in files if rel.endswith(".parquet")):
        try:
            idx = column_array(read_parquet(f, ["episode_index"], schema_filter=True).column("episode_index"))
        except (ParquetUnreadable, KeyError, ValueError):  # gather() records the file as unreadable
            continue
        if idx.ndim != 1 or idx.dtype.kind not in "iuf":
            continue
        for i in sorted({int(v) for v in idx.tolist() if v == v and float(v).is_integer()}):
            refs.append(EpisodeRef(f"episode_{i:06d}", f.relative_to(path).as_posix(), str(i), "lerobot"))
    return refs, [(episode_id(rel), rel) for rel in outside if rel.endswith(".parquet")]


def episode_videos(root: Path, ref: EpisodeRef) -> list[str]:
    """The present video files (relative to root) the episode's cameras are decoded from."""
    data_root = dataset_root(root, ref.path)
    try:
        meta = _meta(data_root)
        rels = [meta.video_rel(int(ref.locator), key) for key in meta.video_keys()]
    except (OSError, KeyError, ValueError, IndexError, TypeError, InputError):
        return []
    prefix = data_root.relative_to(root).as_posix() if data_root != root else ""
    return sorted({f"{prefix}/{rel}" if prefix else rel for rel in rels if rel and (data_root / rel).is_file()})


RUN_EPISODES = 64  # at most this many episodes in one map unit, whatever their lengths


def episode_runs(root: Path, refs: list[EpisodeRef]) -> list[tuple[EpisodeRef, ...]]:
    """Consecutive episodes of one data file cut into map units of about one decoded window:
    ``WINDOW_ROWS`` rows by their declared lengths (at most ``RUN_EPISODES`` episodes). A worker
    then decodes a window once for all its episodes, where one episode at a time had two workers
    decoding the same rows."""
    try:
        episodes = _meta(dataset_root(root, refs[0].path)).episodes
    except (OSError, ValueError, InputError):
        episodes = {}
    out: list[tuple[EpisodeRef, ...]] = []
    run: list[EpisodeRef] = []
    rows = 0
    for ref in refs:
        length = episodes.get(int(ref.locator), {}).get("length") if str(ref.locator).isdigit() else None
        length = length if isinstance(length, int) and not isinstance(length, bool) and length > 0 else 0
        if run and (rows + length > WINDOW_ROWS or len(run) >= RUN_EPISODES):
            out.append(tuple(run))
            run, rows = [], 0
        run.append(ref)
        rows += length
    if run:
        out.append(tuple(run))
    return out


def _reader():
    from democli.formats import Reader

    return Reader("lerobot", open_lerobot, list_lerobot, companions=episode_videos, runs=episode_runs)


READER = _reader()
