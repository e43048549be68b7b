"""robomimic: one HDF5 file, ``dataset.hdf5``.

    /data@total, /data@env_args (JSON)
    /data/demo_N@num_samples
    /data/demo_N/obs/<key>, /data/demo_N/next_obs/<key>   each state key on its own (robomimic keeps
                                                          low-dim keys apart), images as <camera>_image
    /data/demo_N/actions (T, A) float32, rewards (T,), dones (T,)
    /data/demo_N/timestamp_measured (T,) float32           extra; robomimic ignores it
    /mask/train, /mask/valid, /mask/test                   demo names as byte strings (val is "valid")

``next_obs`` is ``obs`` shifted one step, the last frame repeated (robomimic's SequenceDataset
loads it by default). ``rewards`` and ``dones`` are the source's own (``steps/reward``,
``steps/done``) where it has them; else the reward is 1 on the last step of a successful
episode, 0 otherwise, and ``dones`` is 1 on the last step.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from democli.annotations.sidecar import export_fields, subtasks_json
from democli.exporters import EpisodeInfo, Exporter, Job, Mismatch, declares_names, step_drops, success_of
from democli.exporters.vectors import read_frames
from democli.stages.export import EncodeTask

FILE = "dataset.hdf5"
IMAGE_LEVEL = 1  # gzip level of the camera datasets
MASKS = {"train": "train", "val": "valid", "test": "test"}


WRITTEN = ("obs", "next_obs", "actions", "rewards", "dones", "timestamp_measured")
META_ATTRS = (
    "task_id",
    "task_variant",
    "operator_id",
    "session_id",
    "object_id",
    "environment_config",
    "failure_mode",
    "language",
)


def _robomimic_source(job: Job, episode_id: str) -> tuple[Path, str] | None:
    """(file, demo) when the episode is read straight from a robomimic file's demo, else None."""
    ref = job.refs[episode_id]
    if getattr(ref, "format", None) != "robomimic":
        return None
    return (job.root / ref.path if ref.path else job.root), ref.locator


def demo_names(job: Job, episodes: list[EpisodeInfo]) -> list[str]:
    """The source's own demo names when every episode comes from one robomimic file's demos
    (robomimic sorts demos by number, so they keep their order), else ``demo_<export index>``."""
    srcs = [_robomimic_source(job, e.id) for e in episodes]
    if srcs and all(srcs) and len({f for f, _d in srcs}) == 1 and len({d for _f, d in srcs}) == len(srcs):
        return [d for _f, d in srcs]
    return [f"demo_{i}" for i in range(len(episodes))]


def _copy_source_demo(h5py, src, g, n: int, stride: int = 1) -> None:
    """What the source demo holds beyond what the export writes: ``states``, ``initial_state``,
    the demo's attributes (``model_file``, ...), copied as they are; with export --fps a per-frame
    dataset (one row per source frame, as ``states``) keeps the exported frames only."""
    frames = src.attrs.get("num_samples")
    for name in src:
        if name not in WRITTEN and name not in g:
            item = src[name]
            if stride > 1 and isinstance(item, h5py.Dataset) and item.shape[:1] == (frames,):
                g.create_dataset(name, data=item[()][::stride])
            else:
                src.file.copy(item, g, name=name)
    for k, v in src.attrs.items():
        if k not in g.attrs and k != "num_samples":
            g.attrs[k] = v


def _next(a: np.ndarray) -> np.ndarray:
    return np.concatenate([a[1:], a[-1:]], axis=0) if len(a) else a


def encode(job: Job, task: EncodeTask, episode) -> dict[str, Any]:
    """One episode's vectors and its cameras' frames deflated as HDF5 chunks of one frame each
    (gzip level 1, what h5py's filter writes) (runs in a worker; ``write`` stores them in order)."""
    import zlib

    fr = read_frames(episode, job.layout)
    images = {}
    for path, cam in job.layout.images:
        frames = np.asarray(episode.read(path))
        blobs = [zlib.compress(frame, IMAGE_LEVEL) for frame in np.ascontiguousarray(frames)]
        images[cam] = (frames.shape, frames.dtype.str, blobs)
    return {"frames": fr, "images": images}


def _image_dataset(group, name: str, shape: tuple[int, ...], dtype: str, blobs: list[bytes]) -> None:
    """A camera's (T, H, W[, C]) dataset, one gzip chunk per frame, from chunks already deflated."""
    if not shape[0]:
        group.create_dataset(name, data=np.zeros(shape, dtype=dtype), compression="gzip", compression_opts=IMAGE_LEVEL)
        return
    ds = group.create_dataset(
        name, shape=shape, dtype=dtype, chunks=(1, *shape[1:]), compression="gzip", compression_opts=IMAGE_LEVEL
    )
    for i, blob in enumerate(blobs):
        ds.id.write_direct_chunk((i,) + (0,) * (len(shape) - 1), blob)


def write(job: Job, out: Path, episodes: list[EpisodeInfo]) -> dict[str, dict[str, Any]]:
    import h5py

    out.mkdir(parents=True, exist_ok=True)
    places: dict[str, dict[str, Any]] = {}
    masks: dict[str, list[bytes]] = {m: [] for m in MASKS.values()}
    total = 0
    names = demo_names(job, episodes)
    work = [EncodeTask(index, info) for index, info in enumerate(episodes)]
    with h5py.File(out / FILE, "w", track_order=True) as f:
        data = f.create_group("data", track_order=True)
        for index, (info, done) in enumerate(zip(episodes, job.encoded("robomimic", work))):
            demo = names[index]
            g = data.create_group(demo)
            fr = done["frames"]
            n = fr.frames
            obs, nxt = g.create_group("obs"), g.create_group("next_obs")
            for part in job.layout.state:
                name = part.path.split("/", 1)[1]
                arr = fr.state[:, part.start : part.stop]
                obs.create_dataset(name, data=arr)
                nxt.create_dataset(name, data=_next(arr))
            for _path, cam in job.layout.images:
                shape, dtype, blobs = done["images"][cam]
                _image_dataset(obs, f"{cam}_image", shape, dtype, blobs)
                _image_dataset(nxt, f"{cam}_image", shape, dtype, blobs[1:] + blobs[-1:])  # obs one step on
            g.create_dataset("actions", data=fr.action)
            rewards = np.zeros(n, dtype=np.float64)
            dones = np.zeros(n, dtype=np.int64)
            annotated = export_fields(job.root, info.id, fr.metadata)
            success = success_of(job.root, info.id, fr.metadata)
            if n:
                dones[-1] = 1
                rewards[-1] = 1.0 if success else 0.0  # robomimic's sparse reward; unknown: no @success
            if "reward" in fr.steps:  # the source's own per-step signals, as they are
                rewards = fr.steps["reward"].astype(np.float64)
            if "done" in fr.steps:
                dones = fr.steps["done"].astype(np.int64)
            g.create_dataset("rewards", data=rewards)
            g.create_dataset("dones", data=dones)
            g.create_dataset("timestamp_measured", data=fr.measured.astype(np.float32))
            g.attrs["num_samples"] = n
            g.attrs["democli_episode"] = info.id
            if success is not None:  # three-valued: the attribute is absent when success is unknown
                g.attrs["success"] = success
            for k in META_ATTRS:
                v = fr.metadata.get(k)
                if isinstance(v, (str, int, float)) and not isinstance(v, bool):
                    g.attrs[k] = v
            if fr.task:
                g.attrs["task"] = fr.task
            source = _robomimic_source(job, info.id)
            if source is not None:
                with h5py.File(source[0], "r") as sf:
                    _copy_source_demo(h5py, sf["data"][source[1]], g, n, job.stride)
            if annotated is not None:  # docs/annotations.md; absent without a sidecar
                g.attrs["success_source"] = annotated["success_source"] or ""
                g.attrs["failure_mode"] = annotated["failure_mode"] or ""
                g.attrs["subtasks"] = subtasks_json(annotated["segments"])
                g.attrs["subtasks_set_by"] = annotated["segments_set_by"] or ""
            total += n
            masks[MASKS[info.split]].append(demo.encode("utf-8"))
            places[info.id] = {"index": index, "split": info.split, "demo": demo}
        data.attrs["total"] = total
        kept = _source_data_attrs(h5py, job, episodes)
        for k, v in kept.items():
            data.attrs[k] = v
        if "env_args" not in kept:
            data.attrs["env_args"] = json.dumps(
                {
                    "env_name": job.contract.name,
                    "type": 2,
                    "env_kwargs": {
                        "note": "recorded demonstrations exported by democli; no simulator",
                        "control_freq": job.layout.hz,
                    },
                },
                sort_keys=True,
            )
        mask = f.create_group("mask")
        for name, demos in masks.items():
            if demos:
                mask.create_dataset(name, data=np.array(demos, dtype=f"S{max(len(d) for d in demos)}"))
    return places


def _source_data_attrs(h5py, job: Job, episodes: list[EpisodeInfo]) -> dict:
    """The source robomimic file's ``/data`` attributes but ``total`` (``env_args`` verbatim), when
    every exported episode comes from that one file."""
    files = {s[0] for s in (_robomimic_source(job, e.id) for e in episodes) if s is not None}
    if len(files) != 1 or any(_robomimic_source(job, e.id) is None for e in episodes):
        return {}
    with h5py.File(next(iter(files)), "r") as sf:
        kept = {k: v for k, v in sf["data"].attrs.items() if k != "total"}
    if job.stride > 1 and "env_args" in kept:  # export --fps: the rate env_args states is the exported one
        try:
            env = json.loads(kept["env_args"])
        except (TypeError, ValueError):
            env = None
        if isinstance(env, dict) and isinstance(env.get("env_kwargs"), dict) and "control_freq" in env["env_kwargs"]:
            env["env_kwargs"]["control_freq"] = job.layout.hz
            kept["env_args"] = json.dumps(env)
    return kept


def drops(job: Job) -> list[dict]:
    out = [{"field": "robot_type", "reason": "robomimic has no robot field (env_args names the environment)"}]
    if declares_names(job):
        out.append(
            {
                "field": "dimension names",
                "reason": "robomimic keeps each key apart but has no per-dimension names; the card lists them",
            }
        )
    if any(_robomimic_source(job, e.id) is None for e in job.episodes) and any(
        _robomimic_source(job, e.id) is not None for e in job.episodes
    ):
        out.append(
            {
                "field": "env_args",
                "reason": "the episodes come from more than one source: env_args is democli's, not the source's",
            }
        )
    srcs = {s[0] for s in (_robomimic_source(job, e.id) for e in job.episodes) if s}
    if len(srcs) > 1:
        out.append(
            {
                "field": "demo ids",
                "reason": "the episodes come from several robomimic files: demos are "
                "renumbered demo_<export index> (episode_map.json maps them)",
            }
        )
    out += step_drops(job, ("reward", "done"), "robomimic holds rewards and dones per step, not a success")
    if any(success_of(job.root, e.id, e.metadata) is None and "reward" not in e.steps for e in job.episodes):
        out.append(
            {
                "field": "rewards",
                "reason": "robomimic's reward cannot say unknown: an episode of unknown "
                "success has no @success attribute and rewards 0",
            }
        )
    return out


# -- verification with robomimic's SequenceDataset -------------------------------------------------


def verify(out: Path, source: Path) -> dict:
    """Load ``out`` with robomimic's SequenceDataset (train and valid filter keys), compare every value."""
    from democli.exporters import consumer

    with consumer("robomimic", "pip install 'democli[robomimic]'"):
        import robomimic.utils.obs_utils as obs_utils
        from robomimic.utils.dataset import SequenceDataset
    import h5py

    from democli.exporters.check import SourceEpisodes

    src = SourceEpisodes(source, export=out)
    checked = {"datasets": 0, "episodes": 0, "frames": 0, "filters": []}
    for path in sorted(Path(out).glob(f"**/{FILE}")):
        top = path.parent
        emap = json.loads((top / "episode_map.json").read_text(encoding="utf-8"))["episodes"]
        by_demo = {v["demo"]: k for k, v in emap.items()}
        with h5py.File(path, "r") as f:
            first = f["data"][next(iter(f["data"]))]
            images = [k for k in first["obs"] if k.endswith("_image")]
            low = [k for k in first["obs"] if k not in images]
            filters = [k for k in ("train", "valid", "test") if k in f.get("mask", {})]
        obs_utils.initialize_obs_utils_with_obs_specs({"obs": {"low_dim": low, "rgb": images}})
        for filt in filters:
            ds = SequenceDataset(
                hdf5_path=str(path),
                obs_keys=tuple(low + images),
                dataset_keys=("actions", "rewards", "dones"),
                frame_stack=1,
                seq_length=1,
                pad_frame_stack=True,
                pad_seq_length=True,
                get_pad_mask=False,
                goal_mode=None,
                hdf5_cache_mode=None,
                hdf5_use_swmr=True,
                hdf5_normalize_obs=False,
                filter_by_attribute=filt,
                load_next_obs=True,
            )
            index = 0
            for demo in ds.demos:
                eid = by_demo[demo]
                want = src.frames(eid)
                pix = src.images(eid)
                if ds._demo_id_to_demo_length[demo] != want.frames:
                    raise Mismatch("num_samples", eid, None)
                for i in range(want.frames):
                    item = ds[index]
                    index += 1
                    for part in src.layout.state:
                        name = part.path.split("/", 1)[1]
                        got = np.asarray(item["obs"][name])[0]
                        if not np.array_equal(got, want.state[i, part.start : part.stop]):
                            raise Mismatch(f"obs/{name}", eid, i, f"{got.tolist()}")
                        got_next = np.asarray(item["next_obs"][name])[0]
                        j = min(i + 1, want.frames - 1)
                        if not np.array_equal(got_next, want.state[j, part.start : part.stop]):
                            raise Mismatch(f"next_obs/{name}", eid, i)
                    if not np.array_equal(np.asarray(item["actions"])[0], want.action[i]):
                        raise Mismatch("actions", eid, i, f"{np.asarray(item['actions'])[0].tolist()}")
                    for cam, frames in pix.items():
                        got = np.asarray(item["obs"][f"{cam}_image"])[0]
                        if got.shape != frames[i].shape:  # processed: (C, H, W) float in [0, 1]
                            got = np.round(np.moveaxis(got, 0, -1) * 255.0)
                        if not np.array_equal(got.astype(np.uint8), frames[i]):
                            raise Mismatch(f"obs/{cam}_image", eid, i)
                checked["episodes"] += 1
                checked["frames"] += want.frames
            if index != len(ds):
                raise Mismatch(f"mask/{filt}", "-", None, f"{len(ds)} samples, the source has {index}")
            checked["filters"].append(filt)
        # A batch, as a training loop draws it.
        import torch.utils.data

        ds = SequenceDataset(
            hdf5_path=str(path),
            obs_keys=tuple(low + images),
            dataset_keys=("actions",),
            frame_stack=2,
            seq_length=4,
            filter_by_attribute="train",
        )
        batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True)))
        span = 2 - 1 + 4  # robomimic fetches frame_stack - 1 + seq_length steps
        if tuple(batch["actions"].shape) != (8, span, src.layout.action_dim):
            raise Mismatch("batch actions", "-", None, f"shape {tuple(batch['actions'].shape)}")
        for part in src.layout.state:
            name = part.path.split("/", 1)[1]
            if tuple(batch["obs"][name].shape) != (8, span, part.stop - part.start):
                raise Mismatch(f"batch obs/{name}", "-", None, f"shape {tuple(batch['obs'][name].shape)}")
        checked["batch_actions_shape"] = list(batch["actions"].shape)
        checked["datasets"] += 1
    return checked


EXPORTER = Exporter(
    "robomimic",
    write,
    "robomimic HDF5 (one file, train/valid/test masks)",
    "robomimic 0.3.0 SequenceDataset",
    verify=verify,
    extra="robomimic",
    requires=("robomimic", "torch"),
    distribution="robomimic",
    checks=(
        "SequenceDataset with each filter key (train, valid, test): every sample's obs, "
        "next_obs and actions equal the source",
        "a DataLoader batch (frame_stack 2, seq_length 4) has the source's shapes",
    ),
    drops=drops,
    encode=encode,
)
