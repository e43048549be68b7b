"""LeRobot metadata, v2.1 and v3.0: ``meta/info.json`` (checked for the types the reader relies
on before any template is formatted), the per-episode rows (``meta/episodes/*.parquet`` or
``meta/episodes.jsonl``), the tasks, and how a feature is named and shaped in democli.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from democli.errors import InputError, read_json
from democli.safepath import UnsafePath, check_component, check_template, read_regular, safe_join, walk_files
from democli.formats.episode import step_signal
from democli.formats.lerobot.parquet import _parquet_rows
from democli.formats.lerobot.paths import TEMPLATE_FIELDS, LinkOut

INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
JSONL_LIMIT = 1 << 30  # meta/*.jsonl: a million episodes' rows fit; a FIFO or /dev/zero does not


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


INFO_HINT = "fix meta/info.json (LeRobot's own writer gives every field its type) or re-export the dataset"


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
                # needs them (facts.py reads those rows): ~40 MB a process at 2,000 episodes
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
        joined = self.__dict__.setdefault("_joined", set())  # thousands of episodes share a few files
        if (rel, what) not in joined:
            safe_join(self.root, rel, what=f"{self.root / 'meta' / 'info.json'}: {what}")
            joined.add((rel, what))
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


_METAS: dict[tuple, Meta] = {}


def _meta(root: Path) -> Meta:
    st = (root / "meta" / "info.json").stat()
    key = (str(root), st.st_mtime_ns, st.st_size)
    if key not in _METAS:
        _METAS.clear()
        _METAS[key] = Meta(root)
    return _METAS[key]
