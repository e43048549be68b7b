"""Diffusion Policy: a zarr v2 replay buffer as diffusion_policy's ``ReplayBuffer`` loads it.

    replay_buffer.zarr/data/state (N, S) float32
    replay_buffer.zarr/data/action (N, A) float32
    replay_buffer.zarr/data/<camera> (N, H, W, 3) uint8
    replay_buffer.zarr/data/timestamp_measured (N,) float32
    replay_buffer.zarr/data/reward, done, success (N,)  the source's per-step signals, when every episode has them
    replay_buffer.zarr/meta/episode_ends (E,) int64    exclusive end of each episode, increasing
    config.yaml                                       keys, shape_meta, horizon / n_obs_steps /
                                                      n_action_steps, the train normalisation statistics

``horizon`` is ``--chunk``, ``n_obs_steps`` is ``--history`` and ``n_action_steps`` is
``chunk // 2`` (diffusion_policy's defaults are 16, 2, 8). diffusion_policy is not on a
package registry: the layout is checked, not loaded by it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from democli.exporters import STEP_DTYPES, EpisodeInfo, Exporter, Job, Mismatch, held_steps, step_drops, zarr2
from democli.exporters.vectors import read_frames
from democli.stages.export import EncodeTask

ZARR = "replay_buffer.zarr"
LOW_DIM_CHUNK = 4096
IMAGE_CHUNK = 16


def config(job: Job, episodes: list[EpisodeInfo]) -> dict:
    lay = job.layout
    obs: dict[str, Any] = {
        cam: {"shape": [lay.image_shapes[cam][2], *lay.image_shapes[cam][:2]], "type": "rgb"} for cam in lay.cameras
    }
    obs["state"] = {"shape": [lay.state_dim], "type": "low_dim"}
    ranges: dict[str, list[int]] = {}
    pos = 0
    for split in ("train", "val", "test"):
        n = sum(1 for e in episodes if e.split == split)
        if n:
            ranges[split] = [pos, pos + n]
            pos += n
    stats = {"state": job.stats.get("observation.state"), "action": job.stats.get("action")}
    for cam in lay.cameras:
        stats[cam] = job.stats.get(f"observation.images.{cam}")
    return {
        "dataset_path": ZARR,
        "shape_meta": {"obs": obs, "action": {"shape": [lay.action_dim]}},
        "horizon": job.chunk,
        "n_obs_steps": job.history,
        "n_action_steps": max(1, job.chunk // 2),
        "fps": lay.hz,
        "state_names": lay.state_names,
        "action_names": lay.action_names,
        "episode_splits": ranges,
        "normalizer": {k: v for k, v in stats.items() if v is not None},
    }


def encode(job: Job, task: EncodeTask, episode) -> dict[str, Any]:
    """One episode's rows of every data/ array, read and cast to the array's dtype (runs in a
    worker). The arrays are uncompressed, so a chunk is its rows' bytes: the chunks that lie
    inside this episode are written here, where ``write`` made their array's folder; the rows
    of the chunks it shares with the episodes before and after it go back to ``write``, which
    joins them in episode order (``zarr2.write_chunks``)."""
    lay = job.layout
    fr = read_frames(episode, lay)
    rows: dict[str, np.ndarray] = {
        "state": np.ascontiguousarray(fr.state, dtype=np.float32),
        "action": np.ascontiguousarray(fr.action, dtype=np.float32),
        "timestamp_measured": np.ascontiguousarray(fr.measured, dtype=np.float32),
    }
    for path, cam in lay.images:
        rows[cam] = np.ascontiguousarray(episode.read(path), dtype=np.uint8)
    for signal in task.args["signals"]:
        rows[signal] = np.ascontiguousarray(fr.steps[signal], dtype=STEP_DTYPES[signal])
    start = task.args["start"]
    parts = {
        name: zarr2.write_chunks(Path(task.args["arrays"][name][0]), data, start, task.args["arrays"][name][1])
        for name, data in rows.items()
    }
    return {"parts": parts, "frames": fr.frames}


def write(job: Job, out: Path, episodes: list[EpisodeInfo]) -> dict[str, dict[str, Any]]:
    import yaml

    lay = job.layout
    root = zarr2.group(out / ZARR)
    data, meta = zarr2.group(root / "data"), zarr2.group(root / "meta")
    writers = {
        "state": zarr2.ArrayWriter(data / "state", (lay.state_dim,), np.float32, LOW_DIM_CHUNK),
        "action": zarr2.ArrayWriter(data / "action", (lay.action_dim,), np.float32, LOW_DIM_CHUNK),
        "timestamp_measured": zarr2.ArrayWriter(data / "timestamp_measured", (), np.float32, LOW_DIM_CHUNK),
    }
    for cam in lay.cameras:
        writers[cam] = zarr2.ArrayWriter(data / cam, lay.image_shapes[cam], np.uint8, IMAGE_CHUNK)
    signals = held_steps(episodes)  # the source's reward / done / success, where every episode has it
    for signal in signals:
        writers[signal] = zarr2.ArrayWriter(data / signal, (), STEP_DTYPES[signal], LOW_DIM_CHUNK)
    ends: list[int] = []
    places: dict[str, dict[str, Any]] = {}
    total = 0
    arrays = {name: (str(w.path), w.chunk0) for name, w in writers.items()}
    firsts = np.cumsum([0] + [e.frames for e in episodes])
    work = [
        EncodeTask(index, info, {"signals": tuple(signals), "start": int(firsts[index]), "arrays": arrays})
        for index, info in enumerate(episodes)
    ]
    for index, (info, done) in enumerate(zip(episodes, job.encoded("diffusion-policy", work))):
        frames = done["frames"]
        if frames != info.frames:  # the episode changed between the two reads: its chunks are misplaced
            raise RuntimeError(f"episode {info.id}: {frames} frames encoded, {info.frames} counted")
        for name, (head, chunks, tail) in done["parts"].items():
            writers[name].append(head)
            writers[name].skip(chunks)
            writers[name].append(tail)
        places[info.id] = {"index": index, "split": info.split, "from_index": total, "to_index": total + frames}
        total += frames
        ends.append(total)
    for w in writers.values():
        w.close()
    zarr2.array(meta / "episode_ends", np.asarray(ends, dtype=np.int64), max(1, len(ends)))
    (out / "config.yaml").write_text(
        yaml.safe_dump(json.loads(json.dumps(config(job, episodes))), sort_keys=True), encoding="utf-8"
    )
    return places


def check_layout(out: Path, source: Path) -> dict:
    """ReplayBuffer's expectations, value by value: zarr v2, episode_ends consistent with the data."""
    from democli.exporters.check import SourceEpisodes

    out = Path(out)
    src = SourceEpisodes(source, export=out)
    emap = json.loads((out / "episode_map.json").read_text(encoding="utf-8"))["episodes"]
    try:
        import zarr  # the real zarr 2.x, when installed
    except ImportError:
        zarr = None
    if zarr is not None:
        group = zarr.open(str(out / ZARR), mode="r")
        read = lambda name: np.asarray(group[name][:])  # noqa: E731
    else:
        read = lambda name: zarr2.read(out / ZARR / name)  # noqa: E731
    for name in (".zgroup", "data/.zgroup", "meta/.zgroup", "meta/episode_ends/.zarray"):
        if not (out / ZARR / name).is_file():
            raise Mismatch(f"{ZARR}/{name}", "-", None, "missing")
        if json.loads((out / ZARR / name).read_text())["zarr_format"] != 2:
            raise Mismatch(f"{ZARR}/{name}", "-", None, "not zarr format 2")
    ends = read("meta/episode_ends")
    state, action = read("data/state"), read("data/action")
    if not (np.diff(ends) > 0).all() or int(ends[-1]) != len(state) or len(action) != len(state):
        raise Mismatch("meta/episode_ends", "-", None, f"ends {ends.tolist()[-3:]}, {len(state)} rows")
    cams = {cam: read(f"data/{cam}") for cam in src.layout.cameras}
    for eid, place in sorted(emap.items(), key=lambda kv: kv[1]["index"]):
        lo, hi = place["from_index"], place["to_index"]
        if int(ends[place["index"]]) != hi:
            raise Mismatch("meta/episode_ends", eid, None)
        want = src.frames(eid)
        for key, a, b in (("data/state", state[lo:hi], want.state), ("data/action", action[lo:hi], want.action)):
            bad = np.flatnonzero(~(a == b).all(axis=1)) if a.shape == b.shape else [0]
            if len(bad):
                raise Mismatch(key, eid, int(bad[0]))
        for cam, arr in src.images(eid).items():
            got = cams[cam][lo:hi]
            bad = np.flatnonzero(~(got == arr).reshape(len(arr), -1).all(axis=1)) if got.shape == arr.shape else [0]
            if len(bad):
                raise Mismatch(f"data/{cam}", eid, int(bad[0]))
    return {
        "episodes": len(emap),
        "frames": int(ends[-1]),
        "reader": "zarr " + zarr.__version__ if zarr else "democli zarr2 (zarr not installed)",
    }


EXPORTER = Exporter(
    "diffusion-policy",
    write,
    "Diffusion Policy zarr v2 replay buffer",
    "diffusion_policy ReplayBuffer",
    verify=check_layout,
    consumer_verified=False,
    distribution="zarr",
    checks=(
        "zarr v2 groups and arrays; meta/episode_ends consistent with the data; every "
        "episode's data/state, data/action and cameras equal the source",
    ),
    drops=lambda job: drops(job),
    encode=encode,
)


def drops(job: Job) -> list[dict]:
    out = [{"field": "task text", "reason": "a replay buffer holds arrays only"}]
    held = {k for e in job.episodes for k, v in e.metadata.items() if v is not None}
    out += [{"field": f"metadata.{k}", "reason": "a replay buffer has no per-episode metadata"} for k in sorted(held)]
    held = tuple(held_steps(job.episodes))
    return out + step_drops(job, held, "a replay buffer's data/<key> spans every episode, and some lack it")
