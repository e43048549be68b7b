"""ACT / ALOHA: one HDF5 file per episode, ``<split>/episode_<i>.hdf5`` (``i`` counts within the split,
as ACT's ``load_data`` opens ``episode_{idx}.hdf5`` for ``idx in range(num_episodes)``).

    /observations/qpos (T, S) float32       the state vector
    /observations/qvel (T, S) float32       its backward difference times control_hz (0 at frame 0)
    /observations/images/<camera> (T, H, W, 3) uint8
    /action (T, A) float32
    /timestamp_measured (T,) float32        extra; ACT ignores it
    root attribute sim = False

ACT is not on a package registry: the layout is checked against its loader's expectations
(equal-rate episodes, qpos/action shapes, the images dict), not loaded by ACT itself.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from democli.exporters import EpisodeInfo, Exporter, Job, Mismatch, declares_names, step_drops
from democli.exporters.vectors import read_frames
from democli.stages.export import EncodeTask


def write(job: Job, out: Path, episodes: list[EpisodeInfo]) -> dict[str, dict[str, Any]]:
    places: dict[str, dict[str, Any]] = {}
    counters: dict[str, int] = {}
    work = []
    for index, info in enumerate(episodes):
        i = counters.get(info.split, 0)
        counters[info.split] = i + 1
        rel = f"{info.split}/episode_{i}.hdf5"
        (out / info.split).mkdir(parents=True, exist_ok=True)
        work.append(EncodeTask(index, info, {"file": str(out / rel)}))
        places[info.id] = {"index": index, "split": info.split, "file": rel}
    for _done in job.encoded("act", work):  # each worker writes its episodes' files
        pass
    return places


def encode(job: Job, task: EncodeTask, episode) -> dict[str, Any]:
    """One episode's HDF5 file, written where ``write`` placed it (runs in a worker)."""
    import h5py

    with h5py.File(task.args["file"], "w") as f:
        fr = read_frames(episode, job.layout)
        f.attrs["sim"] = False
        f.attrs["democli_episode"] = task.info.id
        obs = f.create_group("observations")
        obs.create_dataset("qpos", data=fr.state)
        qvel = np.zeros_like(fr.state)
        if fr.frames > 1:
            qvel[1:] = np.diff(fr.state, axis=0) * np.float32(job.layout.hz)
        obs.create_dataset("qvel", data=qvel)
        images = obs.create_group("images")
        for path, cam in job.layout.images:
            frames = np.asarray(episode.read(path))
            images.create_dataset(
                cam,
                data=frames,
                chunks=(1, *frames.shape[1:]) if len(frames) else None,
                compression="gzip",
                compression_opts=1,
            )
        f.create_dataset("action", data=fr.action)
        f.create_dataset("timestamp_measured", data=fr.measured.astype(np.float32))
    return {"file": task.args["file"]}


def check_layout(out: Path, source: Path) -> dict:
    """What ACT's loader relies on, checked value by value against the source."""
    import json

    import h5py

    from democli.exporters.check import SourceEpisodes

    src = SourceEpisodes(source, export=out)
    emap = json.loads((Path(out) / "episode_map.json").read_text(encoding="utf-8"))["episodes"]
    frames = 0
    for eid, place in sorted(emap.items(), key=lambda kv: kv[1]["index"]):
        want = src.frames(eid)
        with h5py.File(Path(out) / place["file"], "r") as f:
            if f.attrs.get("sim") is None:
                raise Mismatch("@sim", eid, None, "missing")
            qpos, action = f["/observations/qpos"][()], f["/action"][()]
            for key, a, b in (("/observations/qpos", qpos, want.state), ("/action", action, want.action)):
                if a.shape != b.shape:
                    raise Mismatch(key, eid, None, f"shape {a.shape}, the source {b.shape}")
                bad = np.flatnonzero(~(a == b).all(axis=1))
                if len(bad):
                    raise Mismatch(key, eid, int(bad[0]))
            if f["/observations/qvel"].shape != qpos.shape:
                raise Mismatch("/observations/qvel", eid, None, "shape differs from qpos")
            pix = src.images(eid)
            if sorted(f["/observations/images"]) != sorted(pix):
                raise Mismatch("/observations/images", eid, None, f"cameras {sorted(f['/observations/images'])}")
            for cam, arr in pix.items():
                got = f[f"/observations/images/{cam}"][()]
                bad = np.flatnonzero(~(got == arr).reshape(len(arr), -1).all(axis=1)) if got.shape == arr.shape else [0]
                if len(bad):
                    raise Mismatch(f"/observations/images/{cam}", eid, int(bad[0]))
        frames += want.frames
    splits = sorted({p["split"] for p in emap.values()})
    for split in splits:
        n = sum(1 for p in emap.values() if p["split"] == split)
        names = sorted(p.name for p in (Path(out) / split).glob("episode_*.hdf5"))
        if names != sorted(f"episode_{i}.hdf5" for i in range(n)):
            raise Mismatch(f"{split}/episode_N.hdf5", "-", None, "not numbered 0..N-1")
    return {"episodes": len(emap), "frames": frames, "splits": splits}


EXPORTER = Exporter(
    "act",
    write,
    "ACT/ALOHA per-episode HDF5, one folder per split",
    "ACT (tonyzhaozh/act) load_data",
    verify=check_layout,
    consumer_verified=False,
    split_folders=True,
    distribution="h5py",
    checks=(
        "h5py: every episode's /observations/qpos, /action and images equal the source; qvel "
        "shaped as qpos; @sim present; episode_N.hdf5 numbered 0..N-1 per split",
    ),
    drops=lambda job: drops(job),
    encode=encode,
)


def drops(job: Job) -> list[dict]:
    out = [
        {"field": f, "reason": "ACT's episode files hold only qpos, qvel, images and action"}
        for f in ("dimension names", "robot_type", "task text")
        if f != "dimension names" or declares_names(job)
    ]
    held = {k for e in job.episodes for k, v in e.metadata.items() if v is not None}
    out += [{"field": f"metadata.{k}", "reason": "ACT's episode files have no metadata"} for k in sorted(held)]
    return out + step_drops(job, (), "ACT's episode files hold no per-step signals")
