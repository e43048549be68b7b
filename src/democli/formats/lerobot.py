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
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from democli.errors import InputError, read_json
from democli.safepath import (
    UnsafePath,
    check_component,
    check_template,
    h5_source,
    read_regular,
    safe_join,
    walk_files,
)
from democli.formats.episode import ArrayInfo, Blocked, Episode, EpisodeRef, step_signal

INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
JSONL_LIMIT = 1 << 30  # meta/*.jsonl: a million episodes' rows fit; a FIFO or /dev/zero does not
STATS_SAMPLE = 5  # episodes whose statistics are recomputed from the data
_TABLES: dict[tuple, object] = {}  # one decoded data file per process: v3 files hold many episodes


def canonical_name(feature: str) -> str:
    if not feature.startswith(("observation.", "action")) and step_signal(feature):
        return step_signal(feature)  # next.reward, next.done, next.success: steps/<signal>
    if feature == "action":
        return "actions/action"
    if feature.startswith("action."):
        return "actions/" + feature[len("action.") :]
    if feature.startswith("observation."):
        return "observations/" + feature[len("observation.") :]
    return "observations/" + feature


def flat_names(names) -> list[str] | None:
    """Feature names as one flat list: LeRobot writes a list, a one-element nested list or a dict."""
    if isinstance(names, dict):
        values = list(names.values())
        names = values[0] if len(values) == 1 else None
    if isinstance(names, list) and len(names) == 1 and isinstance(names[0], list):
        names = names[0]
    if isinstance(names, list) and all(isinstance(n, str) for n in names):
        return names
    return None


def frame_shape(feature: dict) -> tuple[int, ...]:
    """The per-frame array shape democli presents: images height × width × channels."""
    shape = tuple(int(s) for s in feature.get("shape", ()))
    if feature.get("dtype") in ("video", "image"):
        info = feature.get("info") or {}
        h, w, c = info.get("video.height"), info.get("video.width"), info.get("video.channels")
        names = feature.get("names") or []
        if h and w and c:
            return (int(h), int(w), int(c))
        if len(shape) == 3 and names and names[0] in ("channel", "channels"):
            return (shape[1], shape[2], shape[0])
        return shape
    return () if shape == (1,) and feature.get("dtype") != "video" else shape


def _read_json(path: Path) -> dict:
    return read_json(
        path, message=f"{path}: cannot read LeRobot metadata", hint="a LeRobot dataset needs a readable meta/info.json"
    )


def valid_fps(fps) -> bool:
    """Whether info.json's fps is a rate a clock can be built from: finite and above zero."""
    return _is_int(fps) and fps > 0 or isinstance(fps, float) and math.isfinite(fps) and fps > 0


def _jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    rows, n = [], 0
    try:
        text = read_regular(path, JSONL_LIMIT, follow_symlinks=True, what="LeRobot metadata file").decode("utf-8")
        for n, line in enumerate(text.splitlines(), 1):  # noqa: B007  (n names the line on a failure)
            if line.strip():
                rows.append(json.loads(line))
    except RecursionError:
        raise InputError(
            f"{path}:{n}: cannot read LeRobot metadata: JSON nested too deeply",
            hint="restore the file from the original dataset",
        ) from None
    except InputError as exc:
        raise InputError(f"{path}: cannot read LeRobot metadata: {exc.message}", hint=exc.hint) from None
    except (OSError, ValueError) as exc:
        raise InputError(
            f"{path}:{n}: cannot read LeRobot metadata: {exc}",
            hint="each line must be one JSON object; restore the file from the original dataset",
        ) from None
    return rows


def dataset_root(root: Path, rel: str) -> Path:
    """The LeRobot root a data file belongs to: the nearest folder above it with meta/info.json."""
    here = (root / rel).parent
    key = (str(root), str(here))
    hit = _ROOTS.get(key)  # thousands of episodes share a few data folders: one stat, not a walk
    if hit is not None and (hit / "meta" / "info.json").is_file():
        return hit
    if len(_ROOTS) > 1024:
        _ROOTS.clear()
    _ROOTS[key] = _find_root(root, here)
    return _ROOTS[key]


_ROOTS: dict[tuple[str, str], Path] = {}


def _find_root(root: Path, here: Path) -> Path:
    for folder in [here, *here.parents]:
        if (folder / "meta" / "info.json").is_file():
            return folder
        if folder == root or root not in folder.parents:
            break
    return root


INFO_HINT = "fix meta/info.json (LeRobot's own writer gives every field its type) or re-export the dataset"
TEMPLATE_FIELDS = {
    "data_path": {"chunk_index": 0, "file_index": 0, "episode_chunk": 0, "episode_index": 0},
    "video_path": {"chunk_index": 0, "file_index": 0, "episode_chunk": 0, "episode_index": 0, "video_key": "k"},
}


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_info(info, where: Path) -> None:
    """Raise InputError unless info.json has the types the reader relies on to find the data.

    Only what locating and decoding depend on is checked here; declared totals and splits of
    the wrong type are findings (F201, F202), since the data itself can still be read.
    """

    def bad(what: str) -> InputError:
        return InputError(f"{where}: {what}", hint=INFO_HINT)

    if not isinstance(info, dict):
        raise bad(f"the file holds {type(info).__name__}, not a JSON object")
    features = info.get("features")
    if not isinstance(features, dict):
        raise bad(f"features is {features!r:.40}, not an object of feature name -> description")
    for name, feature in features.items():
        if not isinstance(feature, dict):
            raise bad(f"features.{name} is {feature!r:.40}, not an object with dtype and shape")
        shape = feature.get("shape", [])
        if not isinstance(shape, list) or not all(_is_int(s) and s >= 0 for s in shape):
            raise bad(f"features.{name}.shape is {shape!r:.40}, not a list of sizes")
        if not isinstance(feature.get("dtype"), (str, type(None))):
            raise bad(f"features.{name}.dtype is {feature['dtype']!r:.40}, not a type name")
        if not isinstance(feature.get("info"), (dict, type(None))):
            raise bad(f"features.{name}.info is {feature['info']!r:.40}, not an object")
        vinfo = feature.get("info") or {}
        for k in ("video.height", "video.width", "video.channels"):
            if vinfo.get(k) is not None and not _is_int(vinfo[k]):
                raise bad(f"features.{name}.info.{k} is {vinfo[k]!r:.40}, not a size")
    for key in ("codebase_version",):
        if not isinstance(info.get(key), (str, type(None))):
            raise bad(f"{key} is {info[key]!r:.40}, not a version like 'v3.0'")
    if not isinstance(info.get("fps"), (int, float, type(None))) or isinstance(info.get("fps"), bool):
        raise bad(f"fps is {info['fps']!r:.40}, not a number")
    chunks = info.get("chunks_size")
    if chunks is not None and not (_is_int(chunks) and chunks > 0):
        raise bad(f"chunks_size is {chunks!r:.40}, not a positive count")
    for key, fields in TEMPLATE_FIELDS.items():
        template = info.get(key)
        if template is None and key == "video_path":
            continue
        if not isinstance(template, str) or not template:
            raise bad(
                f"{key} is {template!r:.40}, not a path template like "
                f"'data/chunk-{{chunk_index:03d}}/file-{{file_index:03d}}.parquet'"
            )
        # Checked before it is ever formatted: no field outside the allowed ones, no width that
        # would allocate gigabytes ({file_index:>300000000}), no attribute or index access.
        try:
            check_template(template, fields, what=key)
        except UnsafePath as exc:
            raise bad(f"{exc.message}; it may use {', '.join('{' + f + '}' for f in sorted(fields))}") from None
        try:
            rel = template.format(**fields)
        except (KeyError, ValueError, IndexError, AttributeError) as exc:
            raise bad(
                f"{key} {template[:80]!r} is not a path template LeRobot writes ({type(exc).__name__}: "
                f"{str(exc)[:80]}); it may use {', '.join('{' + f + '}' for f in sorted(fields))}"
            ) from None
        if Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise bad(f"{key} {template[:80]!r} leads outside the dataset folder")
    for name, feature in features.items():
        if feature.get("dtype") == "video":  # its name is the {video_key} of a video file's path
            try:
                check_component(name, what="video feature")
            except UnsafePath as exc:
                raise bad(exc.message) from None


def _layout_version(root: Path) -> str:
    """The version a layout without ``codebase_version`` is written in: v3.0 keeps its episode
    metadata as parquet files under meta/episodes/, v2.x as meta/episodes.jsonl."""
    return "v3.0" if any((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")) else "v2.1"


class LinkOut(UnsafePath):
    """An episode's data or video file is a symbolic link leading outside the dataset folder: the
    listing leaves the episode out as F108 (``rel`` names the file); anywhere else it is exit 2."""

    def __init__(self, rel: str, root: Path):
        super().__init__(
            f"{rel} is a symbolic link to a file outside {root}; not followed",
            hint="put the file itself in the dataset folder",
        )
        self.rel = rel


class Meta:
    """info.json and the per-episode metadata of either version."""

    def __init__(self, root: Path):
        self.root = root
        # The one listing every format shares (safepath.walk_files): nothing is read through a
        # link out of the folder. Metadata is the whole dataset's: a link out under meta/ is exit 2.
        self.links_out = tuple(walk_files(root)[1])
        meta_out = [rel for rel in self.links_out if rel == "meta" or rel.startswith("meta/")]
        if meta_out:
            raise InputError(
                f"{root / meta_out[0]}: a symbolic link to a file outside {root}; democli reads no "
                "LeRobot metadata from outside the dataset folder",
                hint="put the file itself in the dataset folder",
            )
        self.info = _read_json(root / "meta" / "info.json")
        _check_info(self.info, root / "meta" / "info.json")
        declared = self.info.get("codebase_version")
        self.version = declared if declared else _layout_version(root)
        self.features: dict = self.info["features"]
        # 0, negative, NaN or Inf is no rate (F216 says so): nothing divides by it
        self.fps = self.info.get("fps") if valid_fps(self.info.get("fps")) else None
        self.chunks = int(self.info.get("chunks_size") or 1000)
        self.episodes: dict[int, dict] = {}
        self.tasks: dict[int, str] = {}
        if self.v3:
            for f in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
                # per-episode statistics are most of these files and only the driver's sample
                # needs them (lerobot_facts reads those rows): ~40 MB a process at 2,000 episodes
                for row in _parquet_rows(f, skip_prefix="stats/"):
                    self.episodes[_row_index(row, "episode_index", f)] = row
            tasks = root / "meta" / "tasks.parquet"
            if tasks.is_file():
                for row in _parquet_rows(tasks):
                    name = row.get("task", row.get("__index_level_0__"))
                    self.tasks[_row_index(row, "task_index", tasks)] = name
        else:
            f = root / "meta" / "episodes.jsonl"
            for row in _jsonl(f):
                self.episodes[_row_index(row, "episode_index", f)] = row
            f = root / "meta" / "tasks.jsonl"
            for row in _jsonl(f):
                self.tasks[_row_index(row, "task_index", f)] = row.get("task")

    @property
    def v3(self) -> bool:
        return self.version.startswith("v3")

    def _file_of(self, index: int, prefix: str) -> tuple[int, int]:
        ep = self.episodes.get(index, {})
        try:
            return int(ep.get(f"{prefix}chunk_index") or 0), int(ep.get(f"{prefix}file_index") or 0)
        except (TypeError, ValueError):
            raise InputError(
                f"{self.root / 'meta' / 'episodes'}: episode {index} names its {prefix}chunk_index/"
                f"file_index as {ep.get(prefix + 'chunk_index')!r:.20}/"
                f"{ep.get(prefix + 'file_index')!r:.20}, not numbers",
                hint="re-write the episode metadata with LeRobot or re-export the dataset",
            ) from None

    def leads_out(self, rel: str) -> bool:
        """Whether rel is, or lies below, a symbolic link leading outside the dataset folder."""
        return any(rel == link or rel.startswith(link + "/") for link in self.links_out)

    def _inside(self, rel: str, what: str) -> str:
        """rel, refused (UnsafePath, exit 2) when the built path would leave the dataset folder;
        LinkOut when it is a file reached through a symbolic link out of it (F108 in a listing)."""
        if self.leads_out(rel):
            raise LinkOut(rel, self.root)
        safe_join(self.root, rel, what=f"{self.root / 'meta' / 'info.json'}: {what}")
        return rel

    def data_rel(self, index: int) -> str:
        template = self.info["data_path"]
        if self.v3:
            chunk, file = self._file_of(index, "data/")
            rel = template.format(chunk_index=chunk, file_index=file, episode_chunk=chunk, episode_index=index)
        else:
            rel = template.format(episode_chunk=index // self.chunks, episode_index=index, chunk_index=0, file_index=0)
        return self._inside(rel, "data_path")

    def video_shares(self, key: str) -> dict[str, tuple[dict[int, tuple[int, int]], int]]:
        """Each video file of ``key`` -> the span (lo, hi) of each episode it holds on a scale of
        ``whole``: its declared lengths laid end to end in index order, or one unit each when
        any length is not declared. An episode's share of the file's bytes is that span's. Built once."""
        cache = self.__dict__.setdefault("_video_shares", {})
        if key not in cache:
            members: dict[str, list[tuple[int, int]]] = {}
            for index in sorted(self.episodes):
                try:
                    rel = self.video_rel(index, key)
                except (InputError, KeyError, ValueError, IndexError):
                    continue
                length = self.episodes[index].get("length")
                ok = isinstance(length, int) and not isinstance(length, bool) and length > 0
                members.setdefault(rel, []).append((index, length if ok else 0))
            shares = {}
            for rel, eps in members.items():
                if any(w == 0 for _, w in eps):
                    eps = [(i, 1) for i, _ in eps]
                spans, at = {}, 0
                for i, w in eps:
                    spans[i] = (at, at + w)
                    at += w
                shares[rel] = (spans, at)
            cache[key] = shares
        return cache[key]

    def video_keys(self) -> list[str]:
        return sorted(k for k, v in self.features.items() if v.get("dtype") == "video")

    def video_rel(self, index: int, key: str) -> str:
        template = self.info.get("video_path") or ""
        if self.v3:
            chunk, file = self._file_of(index, f"videos/{key}/")
            rel = template.format(
                video_key=key, chunk_index=chunk, file_index=file, episode_chunk=chunk, episode_index=index
            )
        else:
            rel = template.format(
                episode_chunk=index // self.chunks, video_key=key, episode_index=index, chunk_index=0, file_index=0
            )
        return self._inside(rel, "video_path")


class ParquetUnreadable(ValueError):
    """A parquet file pyarrow cannot decode; the message names the file, not the machine path."""


BATCH_ROWS = 1 << 16  # rows decoded at a time: an episode's slice spans at most two batches


def read_parquet(
    path: Path, columns: list[str] | None = None, schema_filter: bool = False, row_groups: tuple[int, ...] | None = None
):
    """The columns of ``path`` (those it holds, with ``schema_filter``) from the given row groups
    (all when None), decoded on one thread.

    Read as batches through a buffered stream rather than ``read_table``: pyarrow then holds one
    column chunk's pages at a time instead of every compressed chunk of the row group, which at
    lerobot's one row group per file was ~40 MB more peak memory per worker for a 25 MB file.
    pyarrow's many error types (ArrowInvalid, OSError, ...) become ParquetUnreadable; running
    out of memory is not a damaged file and propagates (a worker's limit makes it F106).
    """
    import pyarrow as pa

    f = _parquet_file(path)
    try:
        schema = f.schema_arrow
        if columns is not None:
            absent = [c for c in columns if c not in schema.names]
            if absent and not schema_filter:
                raise ParquetUnreadable(f"it has no column {absent[0]}")
            columns = [c for c in columns if c in schema.names]
        batches = list(
            f.iter_batches(
                batch_size=BATCH_ROWS,
                columns=columns,
                use_threads=False,
                row_groups=list(row_groups) if row_groups is not None else None,
            )
        )
        if batches:
            return pa.Table.from_batches(batches)
        empty = schema.empty_table()
        return empty.select(columns) if columns is not None else empty
    except (MemoryError, ParquetUnreadable):
        raise
    except Exception as exc:
        raise ParquetUnreadable(_first_line(exc).replace(str(path), path.name)) from None


def _parquet_rows(path: Path, skip_prefix: str | None = None) -> list[dict]:
    try:
        columns = None
        if skip_prefix:
            columns = [n for n in _parquet_file(path).schema_arrow.names if not n.startswith(skip_prefix)]
        return read_parquet(path, columns).to_pylist()
    except ParquetUnreadable as exc:
        raise InputError(
            f"{path}: cannot read LeRobot metadata: {exc}", hint="restore this file from the original dataset"
        ) from None


def _row_index(row, key: str, path: Path) -> int:
    value = row.get(key) if isinstance(row, dict) else None
    try:
        if float(value) == int(value):
            return int(value)
    except (TypeError, ValueError, OverflowError):
        pass
    raise InputError(
        f"{path}: a row has {key} {value!r:.30}, not an index", hint="restore this file from the original dataset"
    )


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _table(path: Path, columns: list[str], index: int | None = None):
    """The decoded rows of ``path`` that can hold episode ``index`` (every row when None), and
    their episode row ranges. One such table is kept per process: the episodes of one row group
    are read from one decode.

    Only the row groups whose ``episode_index`` statistics admit the episode are decoded: a
    writer that starts a row group per episode (or per few) then costs one episode's rows, not
    the file's. A file of one row group, as lerobot writes them, is decoded whole, as before.
    """
    st = path.stat()
    ident = (str(path), st.st_size, st.st_mtime_ns)
    groups = _groups_holding(path, ident, index)
    key = (*ident, tuple(columns), groups)
    if key not in _TABLES:
        import pyarrow as pa

        if any(k[0] != ident[0] for k in _TABLES):
            # The previous file's pages: mimalloc keeps them. Not between row groups of one
            # file: the next decode would fault every page in afresh (0.4 ms an episode).
            pa.default_memory_pool().release_unused()
        _TABLES.clear()
        # One thread: democli already runs one reader per core; decoding threads on top only
        # contend for the same cores and each keeps its own allocator arena (~25 MB a file).
        table = read_parquet(path, columns, schema_filter=True, row_groups=groups)
        _TABLES[key] = (table, _row_ranges(table))
    return _TABLES[key]


# file -> each row group's episode_index (min, max), and the groups of each index when narrow
_GROUPS: dict[tuple, tuple[list[tuple[int, int]], dict[int, tuple[int, ...]] | None] | None] = {}


def _groups_holding(path: Path, ident: tuple, index: int | None) -> tuple[int, ...] | None:
    """Row groups whose episode_index range includes ``index``; None means all of them (one row
    group, no statistics, no index asked, or statistics that admit every group)."""
    if index is None:
        return None
    if ident not in _GROUPS:
        if len(_GROUPS) > 64:
            _GROUPS.clear()
        ranges = _episode_ranges_of_groups(path)
        _GROUPS[ident] = (ranges, _index_groups(ranges)) if ranges else None
    found = _GROUPS[ident]
    if found is None:
        return None
    ranges, by_index = found
    if len(ranges) == 1:
        return None
    hits = (
        by_index.get(index, ())
        if by_index is not None
        else tuple(i for i, (lo, hi) in enumerate(ranges) if lo <= index <= hi)
    )
    return hits if len(hits) < len(ranges) else None


def _index_groups(ranges: list[tuple[int, int]]) -> dict[int, tuple[int, ...]] | None:
    """episode index -> the row groups that can hold it, when the ranges are narrow (a row group
    per episode or per few, as writers make them); None for wide ones, scanned per episode."""
    if sum(hi - lo + 1 for lo, hi in ranges) > 4 * len(ranges) + 64:
        return None
    out: dict[int, list[int]] = {}
    for g, (lo, hi) in enumerate(ranges):
        for index in range(lo, hi + 1):
            out.setdefault(index, []).append(g)
    return {k: tuple(v) for k, v in out.items()}


def _parquet_file(path: Path):
    """One open ParquetFile per process: its footer (a few hundred bytes a row group) is parsed
    once, not once per episode read from it."""
    import pyarrow.parquet as pq

    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    if key not in _OPEN:
        close_files()
        try:
            # opened by the name of the descriptor safepath checked: a FIFO or device at a data
            # file's name (open() blocked on a FIFO for ever) is an unreadable file, F101
            with h5_source(path) as name:
                _OPEN[key] = pq.ParquetFile(name, buffer_size=1 << 20, pre_buffer=False)
        except MemoryError:
            raise
        except Exception as exc:
            text = _first_line(exc)
            text = text.split(": ", 1)[-1] if isinstance(exc, InputError) else text
            raise ParquetUnreadable(
                re.sub(r"/proc/self/fd/\d+", path.name, text.replace(str(path), path.name))
            ) from None
    return _OPEN[key]


_OPEN: dict[tuple, object] = {}


def close_files() -> None:
    """Close the open data file: the driver calls it once done, so forked workers share no handle."""
    for f in _OPEN.values():
        f.close()
    _OPEN.clear()


def _episode_ranges_of_groups(path: Path) -> list[tuple[int, int]] | None:
    try:
        meta = _parquet_file(path).metadata
        out = []
        for g in range(meta.num_row_groups):
            group = meta.row_group(g)
            stats = None
            for c in range(group.num_columns):
                column = group.column(c)
                if column.path_in_schema == "episode_index":
                    stats = column.statistics
                    break
            if (
                stats is None
                or not stats.has_min_max
                or stats.null_count
                or not isinstance(stats.min, int)
                or not isinstance(stats.max, int)
            ):
                return None  # no usable statistics in one group: read the whole file
            out.append((stats.min, stats.max))
        return out
    except MemoryError:
        raise
    except Exception:  # a damaged footer (names not UTF-8, ...): read_parquet then reports the file
        return None


def _row_ranges(table) -> dict[int, tuple[int, int]] | None:
    """episode index -> (first row, one past its last row), found once per data file."""
    if "episode_index" not in table.column_names:
        return None
    idx = table.column("episode_index").to_numpy(zero_copy_only=False)
    if not len(idx):
        return {}
    if idx.dtype.kind in "iu" and idx[0] == idx[-1] and (idx == idx[0]).all():  # one episode's row group
        return {int(idx[0]): (0, len(idx))}
    if idx.dtype.kind not in "iu":  # nulls or floats in a malformed file: match each episode as stored
        return (
            {
                int(v): (int(np.flatnonzero(idx == v)[0]), int(np.flatnonzero(idx == v)[-1]) + 1)
                for v in np.unique(idx[np.isfinite(idx)]).tolist()
                if float(v).is_integer()
            }
            if idx.dtype.kind == "f"
            else None
        )
    values, first = np.unique(idx, return_index=True)
    _, last_rev = np.unique(idx[::-1], return_index=True)
    last = len(idx) - 1 - last_rev
    return {int(v): (int(a), int(b) + 1) for v, a, b in zip(values.tolist(), first.tolist(), last.tolist())}


def column_array(column) -> np.ndarray:
    """A parquet column as a (rows, ...) numpy array; lists of equal length become a 2-D array."""
    import pyarrow as pa
    import pyarrow.compute as pc

    col = column.combine_chunks() if hasattr(column, "combine_chunks") else column
    t = col.type
    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
        n = len(col)
        if n == 0:
            return np.zeros((0, t.list_size if pa.types.is_fixed_size_list(t) else 0), dtype=np.float32)
        if not pa.types.is_fixed_size_list(t):
            lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
            if len(set(lengths.tolist())) != 1:
                raise ValueError(f"rows hold lists of different lengths ({int(lengths.min())}-{int(lengths.max())})")
        inner = column_array(pc.list_flatten(col))
        return inner.reshape((n, -1) + inner.shape[1:])
    return col.to_numpy(zero_copy_only=False)


def _numeric(t) -> bool:
    import pyarrow as pa

    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
        return _numeric(t.value_type)
    return pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t)


def unpresentable(column, feature: dict) -> str | None:
    """Why a column declared numeric cannot be presented as one array, or None."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if feature.get("dtype") in ("string", "image", "video"):
        return None
    t = column.type
    if not _numeric(t):
        return f"holds {t}, info.json declares {feature.get('dtype')}"
    if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
        if column.null_count:
            return "has empty (null) rows"
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        lengths = pc.min_max(pc.list_value_length(column))
        if lengths["min"].as_py() != lengths["max"].as_py():
            return f"holds lists of different lengths ({lengths['min'].as_py()}-{lengths['max'].as_py()})"
    return None


class LeRobotEpisode(Episode):
    def __init__(self, ref: EpisodeRef, root: Path, meta: Meta | None = None):
        super().__init__(ref)
        data_root = dataset_root(root, ref.path)
        self.meta = meta or _meta(data_root)
        self.index = int(ref.locator)
        self.native: dict[str, str] = {}
        self._columns: dict[str, str] = {}  # canonical path -> parquet column
        self._videos: dict[str, str] = {}  # canonical path -> video feature name
        self._path = root / ref.path
        ep = self.meta.episodes.get(self.index, {})
        features = self.meta.features
        table, ranges = _table(self._path, sorted(set(features) | set(INDEX_COLUMNS)), self.index)
        if ranges is None:
            self._start, self._stop = (0, table.num_rows) if "episode_index" not in table.column_names else (0, 0)
        else:
            self._start, self._stop = ranges.get(self.index, (0, 0))
        self._table = table.slice(self._start, self._stop - self._start)
        n = self._table.num_rows
        if "timestamp" in self._table.column_names:
            self.arrays["timestamps"] = ArrayInfo((n,), "float64")
            self._columns["timestamps"] = "timestamp"
        for name, feature in sorted(features.items()):
            if name in INDEX_COLUMNS:
                continue
            path = canonical_name(name)
            self.native[name] = path
            if feature.get("dtype") == "video":
                rel = self.meta.video_rel(self.index, name)
                if (self.meta.root / rel).is_file():
                    self.arrays[path] = ArrayInfo((n,) + frame_shape(feature), "uint8", None, "video")
                    self._videos[path] = name
                else:
                    self.blocked[path] = Blocked(path, "missing", f"declared video {rel} is missing")
                continue
            if name not in self._table.column_names:
                continue
            problem = unpresentable(self._table.column(name), feature)
            if problem:  # F204 names it against info.json; the contract's rules see the key as absent
                self.blocked[path] = Blocked(path, "type", f"column {name} {problem}")
                continue
            self._columns[path] = name
            sample = column_array(self._table.column(name).slice(0, 1)) if n else None
            if feature.get("dtype") == "image":
                self.arrays[path] = ArrayInfo((n,) + frame_shape(feature), "uint8", None, "image")
            else:
                shape = sample.shape[1:] if sample is not None else frame_shape(feature)
                dtype = str(sample.dtype) if sample is not None else str(feature.get("dtype"))
                self.arrays[path] = ArrayInfo((n,) + tuple(shape), dtype)
        self.stored_bytes = self._stored_bytes(table.num_rows)
        tasks = ep.get("tasks")
        tasks = [t for t in tasks if isinstance(t, str)] if isinstance(tasks, (list, tuple)) else []
        if not tasks and "task_index" in self._table.column_names and n:
            t = self._table.column("task_index")[0].as_py()
            tasks = [self.meta.tasks[t]] if isinstance(t, int) and t in self.meta.tasks else []
        meta = {"episode_index": self.index, "tasks": tasks, "task": tasks[0] if tasks else None}
        self.metadata_raw = json.dumps(meta, sort_keys=True)

    def _stored_bytes(self, table_rows: int) -> int:
        """The episode's bytes on disk (the manifest's ``bytes``, docs/formats.md): its share of its
        data file, in proportion to its rows, and of each present video file, in proportion to the
        lengths its episode metadata declares (a v2.1 file of one episode counts whole). Shares are
        spans of the file rounded down at both ends, so a file's episodes add up to its size."""

        def span(size: int, lo: int, hi: int, whole: int) -> int:
            return size if whole <= 0 else size * hi // whole - size * lo // whole

        size = self._path.stat().st_size
        total = _parquet_file(self._path).metadata.num_rows
        if table_rows == total:  # the whole file was decoded: the rows' places are the file's
            out = span(size, self._start, self._stop, total)
        else:  # only some row groups: their share, without their place
            out = span(size, 0, self._stop - self._start, total)
        for key in self._videos.values():
            rel = self.meta.video_rel(self.index, key)
            spans, whole = self.meta.video_shares(key).get(rel) or ({self.index: (0, 1)}, 1)
            lo, hi = spans.get(self.index, (0, whole))
            out += span((self.meta.root / rel).stat().st_size, lo, hi, whole)
        return out

    def read(self, path: str) -> np.ndarray:
        return self.read_slice(path, 0, self.arrays[path].frames)

    def read_slice(self, path: str, start: int, stop: int) -> np.ndarray:
        info = self.arrays[path]
        if info.compression == "video":
            return self._decode_video(self._videos[path], start, stop)
        col = self._table.column(self._columns[path]).slice(start, stop - start)
        if info.compression == "image":
            from democli.formats.aloha import decode_jpeg

            return np.stack([decode_jpeg(v["bytes"]) for v in col.to_pylist()])
        arr = column_array(col)
        return arr.astype(np.float64) if path == "timestamps" else arr

    def content_parts(self):
        """The episode's arrays in path order for its content hash; image columns as their stored
        bytes, so a corrupt image is F105's finding (the view reads it) rather than a failure of
        the hash, and hashing decodes no JPEG. A video-backed camera is its segment's encoded
        packets — each frame's packet digest and presentation time from the episode's start, from
        the container index (nothing decoded; the C rules read the same index) — so episodes that
        differ only in a camera hash apart; a video that cannot be indexed hashes as its error
        (C101 names it)."""
        from democli.formats.video import segment_parts

        for path in sorted(self.arrays):
            info = self.arrays[path]
            if info.compression == "video":
                yield path, segment_parts(self, path)
                continue
            if info.compression == "image":
                col = self._table.column(self._columns[path])
                yield (
                    path,
                    [
                        v["bytes"] if isinstance(v, dict) and isinstance(v.get("bytes"), bytes) else b""
                        for v in col.to_pylist()
                    ],
                )
            else:
                yield path, self.read(path)

    def video_segment(self, path: str):
        """(file, index, [start_s, stop_s)) of a video-backed key: the file's container index (no
        decoding) and this episode's time range in it (v3.0 concatenates episodes; v2.1 is the file).
        Raises ``VideoError`` when the file cannot be indexed."""
        from democli.formats.video import read_index

        name = self._videos[path]
        file = self.meta.root / self.meta.video_rel(self.index, name)
        index = read_index(file)
        if not self.meta.v3:
            return file, index, (0.0, None)
        ep = self.meta.episodes.get(self.index, {})
        t0 = float(ep.get(f"videos/{name}/from_timestamp", 0.0) or 0.0)
        t1 = ep.get(f"videos/{name}/to_timestamp")
        return file, index, (t0, float(t1) if t1 is not None else None)

    def frame_times(self, path: str) -> np.ndarray | None:
        """Presentation times of a video-backed key's frames in this episode, seconds from the
        episode's start in its file (lerobot's query is ``from_timestamp + timestamp``); None for a
        key that is not a video. From the container index: nothing is decoded."""
        if path not in self._videos:
            return None
        _file, index, (t0, t1) = self.video_segment(path)
        first, stop = index.segment(t0, t1)
        return index.times[first:stop] - t0

    def video_keys(self) -> list[str]:
        return sorted(self._videos)

    def iter_video(self, path: str, size: tuple[int, int] | None = None):
        """This episode's frames of a video-backed key in one decoding pass, RGB, resized to
        ``size`` = (H, W) by the decoder's scaler when given (the checks look at small frames)."""
        from democli.formats.video import decode

        file, index, (t0, t1) = self.video_segment(path)
        first, stop = index.segment(t0, t1)
        if stop <= first:
            return
        times = index.times[first:stop]
        for _t, frame in decode(file, float(times[0]), float(times[-1]) + index.frame_s, size=size):
            yield frame

    def read_frames(self, path: str, indices) -> np.ndarray:
        """A video-backed key's frames at ``indices`` decoded in one opening of the file."""
        if self.arrays[path].compression != "video" or not len(indices):
            return super().read_frames(path, indices)
        from democli.formats.video import VideoError, decode_at

        file, index, (t0, t1) = self.video_segment(path)
        first, end = index.segment(t0, t1)
        idx = np.asarray(indices, dtype=int)
        if idx.min() < 0 or idx.max() >= end - first:
            raise VideoError(
                f"{file.name}: holds {end - first} frames of episode_{self.index:06d}, frame {idx.max()} was asked for"
            )
        return np.stack([f for _t, f in decode_at(file, index.times[first + idx], frame_s=index.frame_s)])

    def _decode_video(self, name: str, start: int, stop: int) -> np.ndarray:
        """Frames [start, stop) of this episode from its video, decoded with PyAV (threaded)."""
        from democli.formats.video import VideoError, decode

        path = next(p for p, n in self._videos.items() if n == name)
        file, index, (t0, t1) = self.video_segment(path)
        first, end = index.segment(t0, t1)
        if stop > end - first:
            raise VideoError(
                f"{file.name}: holds {end - first} frames of episode_{self.index:06d}, "
                f"frames {start}-{stop - 1} were asked for"
            )
        if stop <= start:
            return np.zeros((0,) + self.arrays[path].frame_shape, dtype=np.uint8)
        times = index.times[first + start : first + stop]
        frames = [f for _t, f in decode(file, float(times[0]), float(times[-1]) + index.frame_s)]
        if len(frames) != stop - start:
            raise VideoError(
                f"{file.name}: decoded {len(frames)} frames where frames {start}-{stop - 1} of "
                f"episode_{self.index:06d} should be"
            )
        return np.stack(frames)


_METAS: dict[tuple, Meta] = {}


def _meta(root: Path) -> Meta:
    st = (root / "meta" / "info.json").stat()
    key = (str(root), st.st_mtime_ns, st.st_size)
    if key not in _METAS:
        _METAS.clear()
        _METAS[key] = Meta(root)
    return _METAS[key]


def open_lerobot(root: Path, ref: EpisodeRef) -> Episode:
    return LeRobotEpisode(ref, root)


def list_lerobot(path: Path, one_file: bool):
    from democli.formats import Listing
    from democli.formats.lerobot_facts import gather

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


def _reader():
    from democli.formats import Reader

    return Reader("lerobot", open_lerobot, list_lerobot, companions=episode_videos)


READER = _reader()
