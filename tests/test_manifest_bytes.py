"""The manifest's per-episode ``bytes``: the episode's bytes on disk, never a decoded size
(docs/validate.md "Bytes"). Known truth from the files themselves: each one-episode file counts
whole, a file shared by episodes is split among them and its episodes add up to its size."""

from __future__ import annotations

import json
import struct

import h5py
import pytest

from conftest import shared_data
from reader_samples import lerobot_clean, robomimic_file
from democli.infer import infer_contract
from democli.pipeline import RunOptions
from democli.pipeline.validate import validate
from democli.summary import summarize
from democli.synth import make_episode

RUN = RunOptions(workers=1, cache_dir=None)


def version_of(folder, tmp_path):
    contract = tmp_path / "contract.yaml"
    contract.write_text(infer_contract(folder).text)
    out = tmp_path / "v"
    validate(folder, out=out, contract=contract, run=RUN)
    return json.loads((out / "dataset.json").read_text()), out


def test_a_lerobot_v21_episode_counts_its_parquet_and_video_files(tmp_path):
    """The real dobot sample (10 episodes, AV1 videos, 23.8 MB): each episode is its data file and
    its video file as they are on disk; `info` says 23.8 MB, not the 2.1 GB its frames decode to."""
    src = shared_data("lerobot/dobot_cr5_v21")
    manifest, out = version_of(src, tmp_path)
    for e in manifest["episodes"]:
        i = int(e["id"].rsplit("_", 1)[1])
        data = src / f"data/chunk-000/episode_{i:06d}.parquet"
        video = src / f"videos/chunk-000/observation.images.top/episode_{i:06d}.mp4"
        assert e["bytes"] == data.stat().st_size + video.stat().st_size, e["id"]
    on_disk = sum(p.stat().st_size for p in (src / "data").rglob("*.parquet")) + sum(
        p.stat().st_size for p in (src / "videos").rglob("*.mp4")
    )
    s = summarize(out)
    assert s["bytes"] == on_disk
    assert 20e6 < s["bytes"] < 30e6


def test_a_lerobot_v30_file_is_shared_by_its_episodes_in_proportion(tmp_path):
    """The real reachy2 v3.0 sample (one data file of 3 episodes, 300/300/299 rows; a video put in
    place): each episode's share of each file is its rows' span, and the shares add up exactly."""
    folder = lerobot_clean(tmp_path / "in")
    data = (folder / "data/chunk-000/file-000.parquet").stat().st_size
    video = (folder / "videos/observation.image/chunk-000/file-000.mp4").stat().st_size
    manifest, _ = version_of(folder, tmp_path)
    got = [e["bytes"] for e in manifest["episodes"]]
    assert sum(got) == data + video
    frames = [e["frames"] for e in manifest["episodes"]]
    assert sorted(frames) == [299, 300, 300]
    for b, n in zip(got, frames):
        assert abs(b - (data + video) * n / sum(frames)) <= 2, (got, frames)


def test_an_rlds_record_counts_its_framed_length(tmp_path):
    """The real bridge sample: a record is its 8-byte length, two CRCs and its payload; the records
    of both shards add up to the shards' sizes."""
    src = shared_data("rlds/bridge_debug/1.0.0")
    shard = next(p for p in src.iterdir() if "-train.tfrecord" in p.name)
    blob, lengths, at = shard.read_bytes(), [], 0
    while at < len(blob):
        (n,) = struct.unpack("<Q", blob[at : at + 8])
        lengths.append(n + 16)
        at += n + 16
    manifest, _ = version_of(src, tmp_path)
    train = [e["bytes"] for e in manifest["episodes"] if e["id"].startswith("train_")]
    assert train == lengths
    shards = sum(p.stat().st_size for p in src.iterdir() if ".tfrecord" in p.name)
    assert sum(e["bytes"] for e in manifest["episodes"]) == shards


@pytest.mark.parametrize("compression", [None, "gzip"])
def test_a_robomimic_demo_counts_what_its_arrays_take_on_disk(tmp_path, compression):
    """Three demos in one file: each counts its arrays' stored bytes (compressed, when they are),
    never the file's size thrice."""
    episodes = [make_episode(40 + 10 * i, i)[0] for i in range(3)]
    folder = tmp_path / "in"
    folder.mkdir()
    path = robomimic_file(folder / "a.hdf5", episodes)
    if compression:
        with h5py.File(path, "a") as f:
            for demo in f["data"].values():
                actions = demo["actions"][()]
                del demo["actions"]
                demo.create_dataset("actions", data=actions, compression=compression)
    stored = {}
    with h5py.File(path, "r") as f:
        for name, demo in f["data"].items():
            arrays = [demo["actions"], *demo["obs"].values()]
            stored[f"a__{name}"] = sum(d.id.get_storage_size() for d in arrays)
    manifest, _ = version_of(folder, tmp_path)
    got = {e["id"]: e["bytes"] for e in manifest["episodes"]}
    assert got == stored
    assert sum(got.values()) <= path.stat().st_size
