"""LeRobot v3.0, written with pyarrow (and PyAV for ``--video``); no torch, no lerobot needed.

The layout is the one lerobot 0.6.1 reads (facts in docs/export.md):

    meta/info.json                         codebase_version v3.0, fps, features, totals, path templates
    meta/stats.json                        train statistics by feature (population std; images (C,1,1) in [0,1])
    meta/tasks.parquet                     task_index, with the task text as the pandas index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: length, file places, stats/<feature>/<stat>
    data/chunk-CCC/file-FFF.parquet        one row per frame
    videos/<key>/chunk-CCC/file-FFF.mp4    with --video: one file per camera, episodes back to back

A feature of shape (1,) is a scalar column (lerobot maps it to ``datasets.Value``); wider
vectors are ``fixed_size_list<float>[n]``; images without video are ``struct<bytes, path>``
holding PNG bytes, which decode to exactly the source pixels.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from democli.annotations.sidecar import export_fields, subtasks_json
from democli.exporters import STEP_DTYPES, EpisodeInfo, Exporter, Job, Mismatch, held_steps, step_drops, success_of
from democli.exporters.rowgroups import RowGroupFile, encode_table
from democli.exporters.vectors import read_frames
from democli.formats.lerobot.paths import DATA_PATH, VIDEO_PATH
from democli.stages.export import EncodeTask, camera_stats

CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
STAT_NAMES = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
STATS_COVER = "stats_cover"  # info.json key: the episodes meta/stats.json covers
MEASURED = "timestamp_measured"  # not observation.*: lerobot would take it for a second state input


def image_key(camera: str) -> str:
    return f"observation.images.{camera}"


def fps_value(hz: float):
    return int(hz) if float(hz).is_integer() else float(hz)


def stats_cover(episodes: list[EpisodeInfo]) -> dict[str, Any]:
    """What meta/stats.json covers: the train split, as export indices (train comes first)."""
    n = sum(1 for e in episodes if e.split == "train")
    return {
        "split": "train",
        "episodes": n,
        "episode_index": [0, n],
        "frames": sum(e.frames for e in episodes if e.split == "train"),
    }


def features(job: Job, video: bool) -> dict[str, dict]:
    lay = job.layout
    out: dict[str, dict] = {
        "observation.state": {"dtype": "float32", "shape": [lay.state_dim], "names": lay.state_names},
        "action": {"dtype": "float32", "shape": [lay.action_dim], "names": lay.action_names},
    }
    for cam in lay.cameras:
        h, w, c = lay.image_shapes[cam]
        ft: dict[str, Any] = {
            "dtype": "video" if video else "image",
            "shape": [h, w, c],
            "names": ["height", "width", "channels"],
        }
        if video:
            ft["info"] = {
                "video.height": h,
                "video.width": w,
                "video.codec": job.codec_name,
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps_value(lay.hz),
                "video.channels": c,
                "has_audio": False,
            }
        out[image_key(cam)] = ft
    out[MEASURED] = {"dtype": "float32", "shape": [1], "names": None}  # lerobot yields float32 anyway
    for signal in held_steps(job.episodes):  # the source's next.reward / next.done / next.success
        out[f"next.{signal}"] = {"dtype": STEP_DTYPES[signal], "shape": [1], "names": None}
    for name, dtype in (
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ):
        out[name] = {"dtype": dtype, "shape": [1], "names": None}
    return out


def drops(job: Job) -> list[dict]:
    held = tuple(held_steps(job.episodes))
    return step_drops(job, held, "a LeRobot feature is in every row, and some episodes lack it")


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_COLOUR = {1: 0, 2: 4, 3: 2, 4: 6}  # 8-bit channels -> PNG colour type: grey, grey+alpha, RGB, RGBA


def png_bytes(frame: np.ndarray) -> bytes:
    """One frame as PNG, which decodes to exactly its pixels (``png_frames`` of one frame)."""
    return png_frames(np.asarray(frame)[None])[0]


def png_frames(frames: np.ndarray) -> list[bytes]:
    """Each (H, W[, C]) frame as PNG bytes. 8-bit frames are written here: every row with PNG's Up
    filter (the byte minus the one above it, modulo 256; taken for the whole episode at once) and
    deflated at level 1 — a third of Pillow's time with its per-row filter search, files as small
    on camera frames. Other dtypes and shapes go through Pillow."""
    import struct
    import zlib

    x = np.asarray(frames)
    channels = 1 if x.ndim == 3 else (x.shape[3] if x.ndim == 4 else 0)
    if x.dtype != np.uint8 or channels not in PNG_COLOUR or 0 in x.shape[1:3]:
        return [_pillow_png(f) for f in x]
    n, h, w = x.shape[:3]
    rows = x.reshape(n, h, w * channels)
    raw = np.empty((n, h, w * channels + 1), dtype=np.uint8)
    raw[:, :, 0] = 2  # filter type Up on every row; the first row's "above" is zeros
    raw[:, 0, 1:] = rows[:, 0]
    np.subtract(rows[:, 1:], rows[:, :-1], out=raw[:, 1:, 1:])
    head = _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, PNG_COLOUR[channels], 0, 0, 0))
    tail = _png_chunk(b"IEND", b"")
    return [PNG_SIGNATURE + head + _png_chunk(b"IDAT", zlib.compress(raw[i], 1)) + tail for i in range(n)]


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    import struct
    import zlib

    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(kind)))


def _pillow_png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def encode(job: Job, task: EncodeTask, episode) -> dict[str, Any]:
    """One episode's data table (PNG images in it, unless --video) encoded as its data file's
    parquet row group, and its per-episode image statistics from the same frames (runs in a
    worker; ``write`` appends the row groups in episode order)."""
    fr = read_frames(episode, job.layout)
    images: dict[str, list[bytes]] = {}
    stats: dict[str, Any] = {}
    for path, cam in job.layout.images:
        frames = None
        if not job.video:  # with --video the driver's video files take the frames
            frames = np.asarray(episode.read(path))
            images[cam] = png_frames(frames)
        if fr.frames:
            stats[image_key(cam)] = camera_stats(job, episode, path, fr.frames, frames)
    table = _table(job, fr, images, task.index, task.args["start"], task.args["task_index"], job.video)
    # the data file's row group, encoded here: the driver appends its bytes (exporters.rowgroups)
    parquet = encode_table(table)
    return {"parquet": parquet, "nbytes": table.nbytes, "frames": fr.frames, "metadata": fr.metadata, "stats": stats}


def _vector_column(arr: np.ndarray):
    import pyarrow as pa

    n = arr.shape[1]
    return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1), type=pa.float32()), n)


def _table(job: Job, fr, images: dict[str, list[bytes]], episode_index: int, start: int, task_index: int, video: bool):
    import pyarrow as pa

    n = fr.frames
    cols: dict[str, Any] = {"observation.state": _vector_column(fr.state), "action": _vector_column(fr.action)}
    if not video:
        for cam in job.layout.cameras:
            cols[image_key(cam)] = pa.StructArray.from_arrays(
                [pa.array(images[cam], type=pa.binary()), pa.array([None] * n, type=pa.string())],
                names=["bytes", "path"],
            )
    frame_index = np.arange(n, dtype=np.int64)
    cols[MEASURED] = pa.array(fr.measured.astype(np.float32), type=pa.float32())
    for signal in held_steps(job.episodes):
        cols[f"next.{signal}"] = pa.array(fr.steps[signal].astype(STEP_DTYPES[signal]))
    cols["timestamp"] = pa.array((frame_index / job.layout.hz).astype(np.float32), type=pa.float32())
    cols["frame_index"] = pa.array(frame_index)
    cols["episode_index"] = pa.array(np.full(n, episode_index, dtype=np.int64))
    cols["index"] = pa.array(np.arange(start, start + n, dtype=np.int64))
    cols["task_index"] = pa.array(np.full(n, task_index, dtype=np.int64))
    return pa.table(cols)


class _Files:
    """Rolls data (or video) files at a size limit, numbering chunk/file as lerobot does."""

    def __init__(self, limit_mb: float):
        self.limit = limit_mb * 1024 * 1024
        self.chunk = self.file = 0
        self.size = 0
        self.used = False

    def place(self, nbytes: int) -> tuple[int, int]:
        if self.used and self.size + nbytes > self.limit:
            self.file += 1
            if self.file >= CHUNKS_SIZE:
                self.chunk, self.file = self.chunk + 1, 0
            self.size = 0
        self.used = True
        self.size += nbytes
        return self.chunk, self.file


def _pandas_meta(index: str, columns: list[tuple[str, str, str]]) -> bytes:
    """The schema metadata pandas writes, so ``pd.read_parquet`` restores ``index`` as the index."""
    return json.dumps(
        {
            "index_columns": [index],
            "column_indexes": [
                {
                    "name": None,
                    "field_name": None,
                    "pandas_type": "unicode",
                    "numpy_type": "object",
                    "metadata": {"encoding": "UTF-8"},
                }
            ],
            "columns": [
                {"name": n, "field_name": n, "pandas_type": pt, "numpy_type": nt, "metadata": None}
                for n, pt, nt in columns
            ],
            "creator": {"library": "pyarrow", "version": "democli"},
            "pandas_version": "2.2.3",
        }
    ).encode()


def write_tasks(root: Path, tasks: list[str]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table(
        {"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)), "task": pa.array(tasks, type=pa.string())}
    )
    table = table.replace_schema_metadata(
        {b"pandas": _pandas_meta("task", [("task_index", "int64", "int64"), ("task", "unicode", "object")])}
    )
    (root / "meta").mkdir(parents=True, exist_ok=True)
    pq.write_table(table, root / "meta" / "tasks.parquet")


def _episodes_table(rows: list[dict]):
    import pyarrow as pa

    keys = list(rows[0])
    return pa.table({k: pa.array([r[k] for r in rows]) for k in keys})


def write(job: Job, out: Path, episodes: list[EpisodeInfo]) -> dict[str, dict[str, Any]]:
    import pyarrow.parquet as pq

    video = job.video
    out.mkdir(parents=True, exist_ok=True)
    feats = features(job, video)
    tasks: list[str] = []
    for ep in episodes:
        if ep.task not in tasks:
            tasks.append(ep.task)
    data_files = _Files(DATA_FILE_MB)
    writers: dict[tuple[int, int], RowGroupFile] = {}
    encoders = {}
    plans = {}
    if video:
        from democli.exporters.video import VideoFiles, copy_plan

        plans = {cam: copy_plan(job, path, episodes) for path, cam in job.layout.images}
        for cam, plan in plans.items():
            job.extra.setdefault("video_copy", {})[image_key(cam)] = plan.reason or "stream copy"
            if plan.reason is None:
                feats[image_key(cam)]["info"]["video.codec"] = plan.codec
        encoders = {
            cam: VideoFiles(out, image_key(cam), job.layout.hz, job.codec, VIDEO_FILE_MB) for cam in job.layout.cameras
        }
    rows: list[dict] = []
    places: dict[str, dict[str, Any]] = {}
    start = 0
    any_annotation = any((job.root / "annotations" / f"{e.id}.json").is_file() for e in episodes)
    any_success = any(success_of(job.root, e.id, e.metadata) is not None for e in episodes)
    carried = metadata_columns(episodes)
    firsts = np.cumsum([0] + [e.frames for e in episodes])
    work = [
        EncodeTask(index, info, {"start": int(firsts[index]), "task_index": tasks.index(info.task)})
        for index, info in enumerate(episodes)
    ]
    try:
        for index, (info, done) in enumerate(zip(episodes, job.encoded("lerobot", work))):
            frames, metadata = done["frames"], done["metadata"]
            if frames != info.frames:  # the episode changed between the two reads
                raise RuntimeError(f"episode {info.id}: {frames} frames encoded, {info.frames} counted")
            row: dict[str, Any] = {"episode_index": index, "tasks": [info.task], "length": frames}
            video_cols: dict[str, Any] = {}
            if video:  # the video files run across episodes: fed here, in episode order
                with job.open(info.id) as episode:
                    for path, cam in job.layout.images:
                        if plans[cam].reason is None:  # encoded packets copied, nothing decoded
                            video_cols.update(encoders[cam].add_copy(episode, path, frames))
                        else:
                            video_cols.update(encoders[cam].add(np.asarray(episode.read(path))))
            place = data_files.place(done["nbytes"])
            if place not in writers:
                for w in writers.values():
                    w.close()
                path = out / DATA_PATH.format(chunk_index=place[0], file_index=place[1])
                path.parent.mkdir(parents=True, exist_ok=True)
                writers.clear()
                writers[place] = RowGroupFile(path)
            writers[place].add(done["parquet"])
            row.update(
                {
                    "data/chunk_index": place[0],
                    "data/file_index": place[1],
                    "dataset_from_index": start,
                    "dataset_to_index": start + frames,
                }
            )
            row.update(video_cols)
            episode_stats = {**info.stats, **done["stats"]}
            for feature in ("observation.state", "action", *[image_key(c) for c in job.layout.cameras]):
                stats = episode_stats.get(feature) or {}
                for stat in STAT_NAMES:
                    if stat in stats:
                        row[f"stats/{feature}/{stat}"] = stats[stat]
            if any_success:  # null where unknown: never False for a missing label
                row["success"] = success_of(job.root, info.id, metadata)
            for k in carried:  # the source's per-episode metadata, as text (null where absent)
                v = info.metadata.get(k)
                row[f"metadata/{k}"] = None if v is None else str(v)
            row["meta/episodes/chunk_index"] = 0
            row["meta/episodes/file_index"] = 0
            if any_annotation:  # docs/annotations.md: columns only in exports of annotated versions
                fields = export_fields(job.root, info.id, metadata) or {
                    "success": metadata.get("success"),
                    "success_source": "metadata",
                    "failure_mode": metadata.get("failure_mode"),
                    "segments": [],
                    "segments_set_by": None,
                }
                row["annotation/success"] = fields["success"] if isinstance(fields["success"], bool) else None
                row["annotation/success_source"] = fields["success_source"]
                row["annotation/failure_mode"] = fields["failure_mode"]
                row["annotation/subtasks"] = subtasks_json(fields["segments"])
                row["annotation/subtasks_set_by"] = fields["segments_set_by"]
            rows.append(row)
            places[info.id] = {
                "index": index,
                "split": info.split,
                "data": DATA_PATH.format(chunk_index=place[0], file_index=place[1]),
                "from_index": start,
                "to_index": start + frames,
            }
            start += frames
    finally:
        for w in writers.values():
            w.close()
        for enc in encoders.values():
            enc.close()
    write_tasks(out, tasks)
    epath = out / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    epath.parent.mkdir(parents=True, exist_ok=True)
    if rows:
        pq.write_table(_episodes_table(rows), epath)
    splits: dict[str, str] = {}
    pos = 0
    for split in ("train", "val", "test"):
        n = sum(1 for e in episodes if e.split == split)
        if n:
            splits[split] = f"{pos}:{pos + n}"
            pos += n
    info = {
        "codebase_version": "v3.0",
        "robot_type": job.extra.get("robot_type") or "unknown",
        "total_episodes": len(episodes),
        "total_frames": start,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": VIDEO_FILE_MB,
        "fps": fps_value(job.layout.hz),
        "splits": splits,
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if video else None,
        "features": feats,
        # meta/stats.json is over the train split only; readers (democli's F205) check it against those rows.
        STATS_COVER: stats_cover(episodes),
    }
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    stats = {k: v for k, v in job.stats.items() if k in feats}
    (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return places


def metadata_columns(episodes: list[EpisodeInfo]) -> list[str]:
    """The metadata fields (but success, its own column) some episode has: ``meta/episodes`` columns
    ``metadata/<field>``, which lerobot loads with the episode table and otherwise ignores."""
    return sorted({k for e in episodes for k, v in e.metadata.items() if v is not None and k != "success"})


# -- verification with lerobot itself -------------------------------------------------------------


def verify(out: Path, source: Path) -> dict:
    """Load ``out`` with ``LeRobotDataset`` and compare every frame with the source version."""
    from democli.exporters import consumer

    with consumer("lerobot", "pip install 'democli[lerobot]' (Python >= 3.12)"):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from democli.exporters.check import SourceEpisodes

    out = Path(out)
    src = SourceEpisodes(source, export=out)
    roots = (
        [out]
        if (out / "meta" / "info.json").is_file()
        else [out / s for s in ("train", "val", "test") if (out / s / "meta" / "info.json").is_file()]
    )
    if not roots:
        raise Mismatch("meta/info.json", "-", None, f"{out} holds no LeRobot dataset")
    checked: dict = {"datasets": 0, "episodes": 0, "frames": 0}
    worst = 0.0
    for root in roots:
        emap = json.loads((root / "episode_map.json").read_text(encoding="utf-8"))["episodes"]
        ds = LeRobotDataset("democli/export", root=root)
        if ds.num_episodes != len(emap):
            raise Mismatch(
                "meta/info.json total_episodes",
                "-",
                None,
                f"lerobot sees {ds.num_episodes} episodes, the export map has {len(emap)}",
            )
        video = bool(ds.meta.video_keys)
        for eid, place in sorted(emap.items(), key=lambda kv: kv[1]["index"]):
            want = src.frames(eid)
            ep = ds.meta.episodes[place["index"]]
            lo, hi = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
            if hi - lo != want.frames:
                raise Mismatch("length", eid, None, f"lerobot has {hi - lo} frames, the source {want.frames}")
            images = src.images(eid)
            for i in range(want.frames):
                item = ds[lo + i]
                for key, arr in (("observation.state", want.state), ("action", want.action)):
                    got = item[key].numpy()
                    if got.shape != arr[i].shape or not np.array_equal(got, arr[i]):
                        raise Mismatch(key, eid, i, f"lerobot {got.tolist()} != source {arr[i].tolist()}")
                if int(item["frame_index"]) != i or int(item["episode_index"]) != place["index"]:
                    raise Mismatch("frame_index", eid, i)
                if abs(float(item["timestamp"]) - np.float32(i / ds.fps)) > 0:
                    raise Mismatch("timestamp", eid, i, f"{float(item['timestamp'])} != {i}/{ds.fps}")
                if float(item[MEASURED]) != float(np.float32(want.measured[i])):
                    raise Mismatch(MEASURED, eid, i)
                if item["task"] != want.task:
                    raise Mismatch("task", eid, i, f"{item['task']!r} != {want.task!r}")
                for signal, values in want.steps.items():  # the source's next.reward / next.done
                    key = f"next.{signal}"
                    if key in ds.features and float(item[key]) != float(values[i].astype(STEP_DTYPES[signal])):
                        raise Mismatch(key, eid, i, f"lerobot {float(item[key])} != source {values[i]}")
                for cam, frames in images.items():
                    got = item[image_key(cam)].numpy()  # (C, H, W) float in [0, 1]
                    got8 = np.round(np.moveaxis(got, 0, -1) * 255.0)
                    if got8.shape != frames[i].shape:
                        raise Mismatch(image_key(cam), eid, i, f"lerobot {got8.shape} != source {frames[i].shape}")
                    diff = np.abs(got8 - frames[i].astype(np.float64))
                    tol = src.video_tolerance if video else 0.0
                    worst = max(worst, float(diff.mean()))
                    if diff.mean() > tol:
                        raise Mismatch(
                            image_key(cam),
                            eid,
                            i,
                            f"mean absolute pixel error {diff.mean():.3f} over the tolerance {tol}",
                        )
                    if video:  # lossy, so also: the decoded frame is nearest its own source frame
                        for j in (i - 1, i + 1):
                            if 0 <= j < want.frames:
                                other = float(np.abs(got8 - frames[j].astype(np.float64)).mean())
                                apart = float(np.abs(frames[j].astype(np.float64) - frames[i]).mean())
                                if apart > 2 * tol and other < diff.mean():
                                    raise Mismatch(
                                        image_key(cam),
                                        eid,
                                        i,
                                        f"the decoded frame is nearer source "
                                        f"frame {j} ({other:.2f}) than its own ({diff.mean():.2f})",
                                    )
            checked["episodes"] += 1
            checked["frames"] += want.frames
        checked["datasets"] += 1
    checked["worst_mean_pixel_error"] = round(worst, 4)
    return checked


EXPORTER = Exporter(
    "lerobot",
    write,
    "LeRobot v3.0 dataset (parquet, PNG images or AV1/h264 video)",
    "lerobot 0.6.1 LeRobotDataset",
    verify=verify,
    extra="lerobot",
    video=True,
    requires=("lerobot",),
    distribution="lerobot",
    drops=drops,
    encode=encode,
    checks=(
        "LeRobotDataset(root=OUT): every frame's observation.state, action, frame_index, episode_index, "
        "timestamp, timestamp_measured and task equal the source",
        "images exact (PNG) or within the video tolerance and nearest their own source frame",
    ),
)
