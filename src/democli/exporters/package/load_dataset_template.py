"""Load this export as a PyTorch Dataset, standalone: numpy, torch and the format's own reader.

    python load_dataset.py [--split train] [--batch-size 8] [--chunk-size 16]   # prints one batch's shapes
    from load_dataset import make_loader
    loader = make_loader(split="train", batch_size=32, chunk_size=16, history=2)

One item per frame t of the chosen split's episodes:

    observation.state               (history, S) float32   frames t-history+1 .. t (before the start: frame 0, padded)
    action                          (chunk_size, A) float32  frames t .. t+chunk_size-1 (after the end: the last, padded)
    observation.images.<camera>     (history, 3, H, W) float32 in [0, 1], then image_transform
    observation_pad, action_pad     bool masks, True where a step was padded
    episode, frame_index            the episode's id and t

Each key of the vectors is normalised by its own policy in stats.json, whose statistics are
over the train split only (so val and test are normalised as training was): mean_std
((x - mean) / std, a zero std left at 1), min_max and quantile (to [-1, 1] between min/max or
q01/q99), none. ``normalize=False`` gives the stored values.

Generated from the export's contract; SPEC below is what it read (keys, cameras, end effector).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

SPEC: dict = {}  # written by the exporter

ROOT = Path(__file__).resolve().parent


# -- readers: one per format, each returning an episode's raw vectors and frames -------------------


def _png(data: bytes) -> np.ndarray:
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


class LeRobotReader:
    """meta/info.json, data/*.parquet (pyarrow); images as PNG bytes in the parquet rows, or (an
    export with --video) MP4 files decoded with PyAV, episodes back to back at ``fps``."""

    def __init__(self, root: Path):
        import pyarrow.parquet as pq

        self.pq, self.root, self.tables = pq, root, {}
        self.info = json.loads((root / "meta" / "info.json").read_text(encoding="utf-8"))
        self.videos = {}
        if self.info.get("video_path"):
            for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
                for row in pq.read_table(path).to_pylist():
                    self.videos[row["episode_index"]] = row

    def _rows(self, place: dict):
        path = place["data"]
        if path not in self.tables:
            self.tables[path] = self.pq.read_table(self.root / path)
        table = self.tables[path]
        first = int(table.column("index")[0].as_py())
        return table.slice(place["from_index"] - first, place["to_index"] - place["from_index"])

    def vectors(self, place: dict):
        rows = self._rows(place)
        out = []
        for name, dim in (("observation.state", SPEC["state_dim"]), ("action", SPEC["action_dim"])):
            col = rows.column(name).combine_chunks()
            values = col.flatten() if dim > 1 else col
            out.append(np.asarray(values.to_numpy(zero_copy_only=False), np.float32).reshape(len(rows), dim))
        return out[0], out[1]

    def images(self, place: dict, camera: str) -> np.ndarray:
        key = f"observation.images.{camera}"
        if not self.videos:
            return np.stack([_png(c["bytes"]) for c in self._rows(place).column(key).to_pylist()])
        import av

        row, fps = self.videos[place["index"]], float(self.info["fps"])
        path = self.root / self.info["video_path"].format(
            video_key=key, chunk_index=row[f"videos/{key}/chunk_index"], file_index=row[f"videos/{key}/file_index"]
        )
        first, n = round(row[f"videos/{key}/from_timestamp"] * fps), place["to_index"] - place["from_index"]
        frames = []
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            container.seek(int(first / fps / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                k = round(float(frame.pts * stream.time_base) * fps)
                if k >= first:
                    frames.append(frame.to_ndarray(format="rgb24"))
                if len(frames) == n:
                    break
        if len(frames) != n:
            raise SystemExit(f"{path}: {len(frames)} frames from {first}, the episode has {n}")
        return np.stack(frames)


def _varint(buf: bytes, pos: int):
    result = shift = 0
    while True:
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7


def _fields(buf: bytes):
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 2:
            n, pos = _varint(buf, pos)
            value, pos = buf[pos : pos + n], pos + n
        elif wire == 5:
            value, pos = buf[pos : pos + 4], pos + 4
        elif wire == 1:
            value, pos = buf[pos : pos + 8], pos + 8
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        yield number, wire, value


def parse_example(buf: bytes) -> dict:
    """A tf.train.Example as {name: [bytes] | float32 array | int64 array} (no TensorFlow needed)."""
    out = {}
    for _n, _w, features in _fields(buf):
        for _n2, _w2, entry in _fields(features):
            key, value = None, b""
            for m, _w3, v in _fields(entry):
                key, value = (v.decode("utf-8"), value) if m == 1 else (key, v if m == 2 else value)
            for kind, _w4, lst in _fields(value):
                if kind == 1:
                    out[key] = [v for n, _w5, v in _fields(lst) if n == 1]
                elif kind == 2:
                    out[key] = np.concatenate(
                        [np.frombuffer(v, "<f4") for n, _w5, v in _fields(lst) if n == 1] or [np.zeros(0, np.float32)]
                    )
                elif kind == 3:
                    ints = []
                    for n, w, v in _fields(lst):
                        if n == 1 and w == 2:
                            pos = 0
                            while pos < len(v):
                                x, pos = _varint(v, pos)
                                ints.append(x)
                        elif n == 1:
                            ints.append(v)
                    out[key] = np.asarray([x - (1 << 64) if x >= 1 << 63 else x for x in ints], np.int64)
    return out


class RLDSReader:
    """The TFDS folder's TFRecord shards read record by record (tensorflow_datasets reads the same
    folder: tfds.builder_from_directory, see README.md); images are PNG bytes per step."""

    def __init__(self, root: Path):
        self.dir = root / SPEC["rlds_dir"]
        self.cache: tuple | None = None

    def _example(self, place: dict) -> dict:
        key = (place["split"], place["shard"], place["record"])
        if self.cache and self.cache[0] == key:
            return self.cache[1]
        shards = sorted(self.dir.glob(f"*-{place['split']}.tfrecord-{place['shard']:05d}-of-*"))
        if not shards:
            raise SystemExit(f"{self.dir}: no {place['split']} shard {place['shard']}")
        with open(shards[0], "rb") as f:
            for _ in range(place["record"] + 1):
                n = int.from_bytes(f.read(8), "little")
                f.read(4)
                payload = f.read(n)
                f.read(4)
        example = parse_example(payload)
        self.cache = (key, example)
        return example

    def vectors(self, place: dict):
        ex = self._example(place)
        state = np.asarray(ex["steps/observation/state"], np.float32).reshape(-1, SPEC["state_dim"])
        action = np.asarray(ex["steps/action"], np.float32).reshape(-1, SPEC["action_dim"])
        return state, action

    def images(self, place: dict, camera: str) -> np.ndarray:
        return np.stack([_png(b) for b in self._example(place)[f"steps/observation/{camera}"]])


class RobomimicReader:
    """dataset.hdf5 (h5py): /data/demo_N/obs/<key>, /data/demo_N/actions, images as obs/<camera>_image."""

    def __init__(self, root: Path):
        import h5py

        self.file = h5py.File(root / "dataset.hdf5", "r")

    def vectors(self, place: dict):
        demo = self.file["data"][place["demo"]]
        state = (
            np.concatenate(
                [
                    np.asarray(demo["obs"][p["key"]], np.float32).reshape(len(demo["actions"]), -1)
                    for p in SPEC["state"]
                ],
                axis=1,
            )
            if SPEC["state"]
            else None
        )
        return state, np.asarray(demo["actions"], np.float32)

    def images(self, place: dict, camera: str) -> np.ndarray:
        return np.asarray(self.file["data"][place["demo"]]["obs"][f"{camera}_image"])


class ACTReader:
    """One HDF5 file per episode (h5py): /observations/qpos, /action, /observations/images/<camera>."""

    def __init__(self, root: Path):
        import h5py

        self.h5py, self.root = h5py, root

    def vectors(self, place: dict):
        with self.h5py.File(self.root / place["file"], "r") as f:
            return np.asarray(f["observations/qpos"], np.float32), np.asarray(f["action"], np.float32)

    def images(self, place: dict, camera: str) -> np.ndarray:
        with self.h5py.File(self.root / place["file"], "r") as f:
            return np.asarray(f["observations/images"][camera])


class DiffusionPolicyReader:
    """replay_buffer.zarr (zarr 2): data/state, data/action, data/<camera>, episodes back to back."""

    def __init__(self, root: Path):
        import zarr

        self.data = zarr.open(str(root / "replay_buffer.zarr"), mode="r")["data"]

    def vectors(self, place: dict):
        a, b = place["from_index"], place["to_index"]
        return np.asarray(self.data["state"][a:b], np.float32), np.asarray(self.data["action"][a:b], np.float32)

    def images(self, place: dict, camera: str) -> np.ndarray:
        return np.asarray(self.data[camera][place["from_index"] : place["to_index"]])


READERS = {
    "lerobot": LeRobotReader,
    "rlds": RLDSReader,
    "robomimic": RobomimicReader,
    "act": ACTReader,
    "diffusion-policy": DiffusionPolicyReader,
}


# -- the dataset -----------------------------------------------------------------------------------


def normaliser(stats: dict | None):
    """x -> normalised x for one key's stats.json entry (its ``policy`` decides)."""
    policy = (stats or {}).get("policy", "none")
    if not stats or policy == "none":
        return lambda x: x
    if policy == "mean_std":
        mean, std = np.asarray(stats["mean"], np.float32), np.asarray(stats["std"], np.float32)
        std = np.where(std > 0, std, 1.0).astype(np.float32)
        return lambda x: (x - mean) / std
    lo, hi = (stats["min"], stats["max"]) if policy == "min_max" else (stats["q01"], stats["q99"])
    lo, hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
    span = np.where(hi > lo, hi - lo, 1.0).astype(np.float32)
    return lambda x: 2.0 * (x - lo) / span - 1.0


class EpisodeDataset(Dataset):
    def __init__(
        self,
        root=ROOT,
        split: str | None = "train",
        chunk_size: int = SPEC.get("chunk", 16),
        history: int = SPEC.get("history", 2),
        normalize: bool = True,
        image_transform=None,
        images: bool = True,
    ):
        if chunk_size < 1 or history < 1:
            raise ValueError("chunk_size and history must be at least 1")
        self.root = Path(root)
        places = json.loads((self.root / "episode_map.json").read_text(encoding="utf-8"))["episodes"]
        splits = {i: p.get("split", "train") for i, p in places.items()}
        if split is not None and split not in set(splits.values()):
            raise ValueError(f"no episode in split {split!r}; this export has {sorted(set(splits.values()))}")
        self.episodes = sorted(
            ((i, p) for i, p in places.items() if split is None or splits[i] == split), key=lambda e: e[1]["index"]
        )
        self.reader = READERS[SPEC["format"]](self.root)
        self.chunk, self.history, self.image_transform = chunk_size, history, image_transform
        self.cameras = [c["camera"] for c in SPEC["cameras"]] if images else []
        stats = {}
        if normalize:
            stats = json.loads((self.root / "stats.json").read_text(encoding="utf-8")).get("features", {})
        self.norm = {p["path"]: normaliser(stats.get(p["path"])) for p in SPEC["state"] + SPEC["action"]}
        self.lengths = [len(self.reader.vectors(p)[1]) for _i, p in self.episodes]
        self.starts = np.concatenate([[0], np.cumsum(self.lengths)]).astype(np.int64)
        self._cached: tuple | None = None

    def __len__(self) -> int:
        return int(self.starts[-1])

    def episode(self, e: int, normalize: bool = True) -> dict:
        """Episode e of the split whole: state (T, S), action (T, A), images {camera: (T, H, W, 3) uint8}."""
        eid, place = self.episodes[e]
        state, action = self.reader.vectors(place)
        out = {"id": eid, "state": state, "action": action, "images": {}}
        if normalize:
            for name, parts, x in (("state", SPEC["state"], state), ("action", SPEC["action"], action)):
                if parts:
                    out[name] = np.concatenate(
                        [self.norm[p["path"]](x[:, p["start"] : p["stop"]]) for p in parts], axis=1
                    ).astype(np.float32)
        for cam in self.cameras:
            out["images"][cam] = self.reader.images(place, cam)
        return out

    def _vectors(self, e: int) -> dict:
        if self._cached is None or self._cached[0] != e:
            self._cached = (e, self.episode(e))
        return self._cached[1]

    def __getitem__(self, index: int) -> dict:
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(index)
        e = int(np.searchsorted(self.starts, index, side="right") - 1)
        t, n = index - int(self.starts[e]), self.lengths[e]
        obs_idx, act_idx = np.arange(t - self.history + 1, t + 1), np.arange(t, t + self.chunk)
        obs_pad, act_pad = obs_idx < 0, act_idx >= n
        obs_idx, act_idx = np.clip(obs_idx, 0, n - 1), np.clip(act_idx, 0, n - 1)
        v = self._vectors(e)
        item = {
            "observation.state": torch.from_numpy(np.ascontiguousarray(v["state"][obs_idx])),
            "action": torch.from_numpy(np.ascontiguousarray(v["action"][act_idx])),
            "observation_pad": torch.from_numpy(obs_pad),
            "action_pad": torch.from_numpy(act_pad),
            "episode": self.episodes[e][0],
            "frame_index": t,
        }
        for cam in self.cameras:
            frames = (
                torch.from_numpy(np.ascontiguousarray(v["images"][cam][obs_idx])).permute(0, 3, 1, 2).float() / 255.0
            )
            item[f"observation.images.{cam}"] = self.image_transform(frames) if self.image_transform else frames
        return item


def make_loader(
    split: str | None = "train",
    batch_size: int = 32,
    chunk_size: int = SPEC.get("chunk", 16),
    history: int = SPEC.get("history", 2),
    image_transform=None,
    normalize: bool = True,
    shuffle: bool | None = None,
    num_workers: int = 0,
    seed: int = 0,
    root=ROOT,
) -> DataLoader:
    """A DataLoader over one split (shuffled for train unless told), seeded."""
    ds = EpisodeDataset(
        root, split=split, chunk_size=chunk_size, history=history, normalize=normalize, image_transform=image_transform
    )
    return DataLoader(
        ds,
        batch_size=batch_size,
        shuffle=(split == "train") if shuffle is None else shuffle,
        num_workers=num_workers,
        generator=torch.Generator().manual_seed(seed),
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default=None, help="train, val or test (default: train, else the export's own split)")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--chunk-size", type=int, default=SPEC.get("chunk", 16))
    ap.add_argument("--history", type=int, default=SPEC.get("history", 2))
    args = ap.parse_args(argv)
    if args.split is None:  # an export written per split (--split-layout separate) may hold val alone
        places = json.loads((Path(ROOT) / "episode_map.json").read_text(encoding="utf-8"))["episodes"]
        held = sorted({p.get("split", "train") for p in places.values()})
        args.split = "train" if "train" in held or not held else held[0]
    loader = make_loader(args.split, args.batch_size, args.chunk_size, args.history)
    batch = next(iter(loader))
    print(f"{len(loader.dataset)} items in split {args.split} ({len(loader.dataset.episodes)} episodes); one batch:")
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            print(f"  {k}: {tuple(v.shape)} {str(v.dtype).replace('torch.', '')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
