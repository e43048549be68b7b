"""One LeRobot episode: its rows of a data file presented as canonical arrays, its image
columns, and its video-backed cameras (indexed from the container, decoded on demand).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from democli.formats.episode import ArrayInfo, Blocked, Episode, EpisodeRef
from democli.formats.lerobot.meta import INDEX_COLUMNS, Meta, _meta, canonical_name, frame_shape
from democli.formats.lerobot.parquet import _parquet_file, column_array, decoded, unpresentable, whole_column
from democli.formats.lerobot.paths import dataset_root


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
        table, ranges, self._whole, exact_rows = decoded(
            self._path, sorted(set(features) | set(INDEX_COLUMNS)), self.index
        )
        if ranges is None:
            self._start, self._stop = (0, table.num_rows) if "episode_index" not in table.column_names else (0, 0)
        else:
            self._start, self._stop = ranges.get(self.index, (0, 0))
        self._table = table.slice(self._start, self._stop - self._start)
        self._decoded = table  # the rows it was sliced from: columns convert to numpy once for all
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
            whole = whole_column(self._whole, table, name, feature) if n else None
            problem = None if whole is not None else unpresentable(self._table.column(name), feature)
            if problem:  # F204 names it against info.json; the contract's rules see the key as absent
                self.blocked[path] = Blocked(path, "type", f"column {name} {problem}")
                continue
            self._columns[path] = name
            if whole is not None:
                sample = whole[self._start : self._start + 1]
            else:
                sample = column_array(self._table.column(name).slice(0, 1)) if n else None
            if feature.get("dtype") == "image":
                self.arrays[path] = ArrayInfo((n,) + frame_shape(feature), "uint8", None, "image")
            else:
                shape = sample.shape[1:] if sample is not None else frame_shape(feature)
                dtype = str(sample.dtype) if sample is not None else str(feature.get("dtype"))
                self.arrays[path] = ArrayInfo((n,) + tuple(shape), dtype)
        self.stored_bytes = self._stored_bytes(exact_rows)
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
        name = self._columns[path]
        n = self._table.num_rows
        if info.compression is None and 0 <= start < min(stop, n):
            feature = self.meta.features.get(name) or {}
            whole = whole_column(self._whole, self._decoded, name, feature if isinstance(feature, dict) else {})
            if whole is not None:  # this episode's rows of the column converted once for the table
                arr = whole[self._start + start : self._start + min(stop, n)]
                return arr.astype(np.float64) if path == "timestamps" else arr
        col = self._table.column(name).slice(start, stop - start)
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


def open_lerobot(root: Path, ref: EpisodeRef) -> Episode:
    return LeRobotEpisode(ref, root)
