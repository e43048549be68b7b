"""LeRobot datasets, v2.1 and v3.0, read with pyarrow alone (no lerobot, no torch).

v3.0: ``meta/info.json``, ``meta/episodes/chunk-*/file-*.parquet`` (one row per episode: its
data file, row range, video files and time ranges, per-episode stats), data in
``data/chunk-*/file-*.parquet`` holding many episodes, ``meta/tasks.parquet``,
``meta/stats.json``. v2.1: one parquet per episode, ``meta/episodes.jsonl``,
``meta/episodes_stats.jsonl``, ``meta/tasks.jsonl``.

Episodes are ``episode_NNNNNN`` with the episode index as locator. Features are presented as
``observation.<x>`` -> ``observations/<x>``, ``action`` -> ``actions/action``, ``action.<x>``
-> ``actions/<x>``, other per-frame features -> ``observations/<name>``; ``timestamp``
becomes the control clock. Native names are LeRobot's feature names (``source:
observation.state[0:7]``). Video features are checked for presence, not decoded: a present
video is listed with its declared frame shape (height × width × channels), a missing one is
blocked, and F203 reports it once per feature. ``list_lerobot`` also gathers the facts the
F2xx rules compare (totals, splits, declared shapes, videos, statistics on a sample).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from democli.errors import InputError
from democli.formats.episode import ArrayInfo, Blocked, Episode, EpisodeRef

INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
STATS_SAMPLE = 5  # episodes whose statistics are recomputed from the data
_TABLES: dict[tuple, object] = {}  # one decoded data file per process: v3 files hold many episodes


def canonical_name(feature: str) -> str:
    if feature == "action":
        return "actions/action"
    if feature.startswith("action."):
        return "actions/" + feature[len("action."):]
    if feature.startswith("observation."):
        return "observations/" + feature[len("observation."):]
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
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read LeRobot metadata: {exc}",
                         hint="a LeRobot dataset needs a readable meta/info.json") from None


def _jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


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


class Meta:
    """info.json and the per-episode metadata of either version."""

    def __init__(self, root: Path):
        import pyarrow.parquet as pq

        self.root = root
        self.info = _read_json(root / "meta" / "info.json")
        self.version = str(self.info.get("codebase_version", "unknown"))
        self.features: dict = self.info.get("features") or {}
        self.fps = self.info.get("fps")
        self.episodes: dict[int, dict] = {}
        self.tasks: dict[int, str] = {}
        if self.version.startswith("v3"):
            for f in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
                for row in pq.read_table(f).to_pylist():
                    self.episodes[int(row["episode_index"])] = row
            tasks = root / "meta" / "tasks.parquet"
            if tasks.is_file():
                t = pq.read_table(tasks).to_pylist()
                for row in t:
                    name = row.get("task", row.get("__index_level_0__"))
                    self.tasks[int(row["task_index"])] = name
        else:
            for row in _jsonl(root / "meta" / "episodes.jsonl"):
                self.episodes[int(row["episode_index"])] = row
            for row in _jsonl(root / "meta" / "tasks.jsonl"):
                self.tasks[int(row["task_index"])] = row.get("task")

    @property
    def v3(self) -> bool:
        return self.version.startswith("v3")

    def data_rel(self, index: int) -> str:
        template = self.info.get("data_path", "")
        ep = self.episodes.get(index, {})
        chunks = int(self.info.get("chunks_size") or 1000)
        if self.v3:
            return template.format(chunk_index=int(ep.get("data/chunk_index", 0)),
                                   file_index=int(ep.get("data/file_index", 0)))
        return template.format(episode_chunk=index // chunks, episode_index=index)

    def video_keys(self) -> list[str]:
        return sorted(k for k, v in self.features.items() if v.get("dtype") == "video")

    def video_rel(self, index: int, key: str) -> str:
        template = self.info.get("video_path") or ""
        ep = self.episodes.get(index, {})
        chunks = int(self.info.get("chunks_size") or 1000)
        if self.v3:
            return template.format(video_key=key, chunk_index=int(ep.get(f"videos/{key}/chunk_index", 0)),
                                   file_index=int(ep.get(f"videos/{key}/file_index", 0)))
        return template.format(episode_chunk=index // chunks, video_key=key, episode_index=index)


def _table(path: Path, columns: list[str]):
    import pyarrow.parquet as pq

    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns, tuple(columns))
    if key not in _TABLES:
        import pyarrow as pa

        _TABLES.clear()
        pa.default_memory_pool().release_unused()  # the previous file's pages: mimalloc keeps them
        schema = pq.read_schema(path)
        # One thread: democli already runs one reader per core; decoding threads on top only
        # contend for the same cores and each keeps its own allocator arena (~25 MB a file).
        table = pq.read_table(path, columns=[c for c in columns if c in schema.names], use_threads=False)
        _TABLES[key] = (table, _row_ranges(table))
    return _TABLES[key]


def _row_ranges(table) -> dict[int, tuple[int, int]] | None:
    """episode index -> (first row, one past its last row), found once per data file."""
    if "episode_index" not in table.column_names:
        return None
    idx = table.column("episode_index").to_numpy(zero_copy_only=False)
    if not len(idx):
        return {}
    if idx.dtype.kind not in "iu":  # nulls or floats in a malformed file: match each episode as stored
        return {int(v): (int(np.flatnonzero(idx == v)[0]), int(np.flatnonzero(idx == v)[-1]) + 1)
                for v in np.unique(idx[np.isfinite(idx)]).tolist() if float(v).is_integer()} \
            if idx.dtype.kind == "f" else None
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
        table, ranges = _table(self._path, sorted(set(features) | set(INDEX_COLUMNS)))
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
            self._columns[path] = name
            sample = column_array(self._table.column(name).slice(0, 1)) if n else None
            if feature.get("dtype") == "image":
                self.arrays[path] = ArrayInfo((n,) + frame_shape(feature), "uint8", None, "image")
            else:
                shape = sample.shape[1:] if sample is not None else frame_shape(feature)
                dtype = str(sample.dtype) if sample is not None else str(feature.get("dtype"))
                self.arrays[path] = ArrayInfo((n,) + tuple(shape), dtype)
        tasks = list(ep.get("tasks") or [])
        if not tasks and "task_index" in self._table.column_names and n:
            t = int(self._table.column("task_index")[0].as_py())
            tasks = [self.meta.tasks.get(t)] if t in self.meta.tasks else []
        meta = {"episode_index": self.index, "tasks": tasks, "task": tasks[0] if tasks else None}
        self.metadata_raw = json.dumps(meta, sort_keys=True)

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


    def _decode_video(self, name: str, start: int, stop: int) -> np.ndarray:
        """Frames [start, stop) of this episode from its video (only --deep asks for pixels)."""
        try:
            import av
        except ImportError:
            raise ImportError("decoding LeRobot videos (--deep) needs PyAV: pip install 'democli[video]'") from None
        rel = self.meta.video_rel(self.index, name)
        ep = self.meta.episodes.get(self.index, {})
        fps = float(self.meta.fps or 0) or 30.0
        t0 = float(ep.get(f"videos/{name}/from_timestamp", 0.0)) if self.meta.v3 else 0.0
        first, last = t0 + start / fps, t0 + (stop - 1) / fps
        frames = []
        with av.open(str(self.meta.root / rel)) as container:
            stream = container.streams.video[0]
            container.seek(max(0, int(first / stream.time_base)), stream=stream, backward=True)
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base) if frame.pts is not None else None
                if t is None or t < first - 0.5 / fps:
                    continue
                if t > last + 0.5 / fps:
                    break
                frames.append(frame.to_ndarray(format="rgb24"))
        if len(frames) != stop - start:
            raise ValueError(f"{rel}: decoded {len(frames)} frames where frames {start}-{stop - 1} of "
                             f"episode_{self.index:06d} should be")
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
    refs = []
    for index in sorted(meta.episodes):
        refs.append(EpisodeRef(f"episode_{index:06d}", meta.data_rel(index), str(index), "lerobot"))
    if not refs:
        # no episode metadata: fall back to what the data files hold
        refs = _refs_from_data(path, meta)
    support = tuple(sorted(p.relative_to(path).as_posix() for p in (path / "meta").rglob("*") if p.is_file()))
    return Listing(tuple(refs), support, gather(path, meta, refs))


def _refs_from_data(path: Path, meta: Meta) -> list[EpisodeRef]:
    import pyarrow.parquet as pq

    refs = []
    for f in sorted((path / "data").rglob("*.parquet")):
        idx = pq.read_table(f, columns=["episode_index"]).column("episode_index").to_numpy()
        for i in sorted(set(idx.tolist())):
            refs.append(EpisodeRef(f"episode_{i:06d}", f.relative_to(path).as_posix(), str(i), "lerobot"))
    return refs


def _reader():
    from democli.formats import Reader

    return Reader("lerobot", open_lerobot, list_lerobot)


READER = _reader()
