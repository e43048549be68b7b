"""trim: a synthetic episode with 3 s idle at each end and 5 s inside loses exactly those frames in
every stream (control, cameras, capture times, the raw stream), keeps its id, and gets a new hash."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from democli.errors import UsageError
from democli.formats.writer import write_episode
from democli.pipeline import RunOptions
from democli.pipeline.trim import trim
from democli.pipeline.validate import validate
from democli.stages.trim import plan_cuts, remap_segments
from democli.synth import make_episode, synthesize

RUN = RunOptions(workers=0, cache_dir=None)
HZ = 10
HEAD, INSIDE, TAIL, MID = 3 * HZ, 5 * HZ, 3 * HZ, 58  # idle frames; the pause follows moving frame MID
T0 = 1000.0
RAW_HZ = 100


def moving(seed: int = 5):
    """A synthetic episode in motion at every frame: the end effector at 5 cm/s, a delta command
    throughout; joint_positions[:, 0] numbers the frames, a pixel marks them (0: moving)."""
    ep = make_episode(seed, 0)[0]
    m = len(ep.timestamps)
    ep.observations["ee_pose"][:, :3] = (np.array([0.3, 0.0, 0.2]) + np.outer(np.arange(m) / HZ, [0.05, 0, 0])).astype(
        np.float32
    )
    ep.actions["delta_ee"][:] = 0.3
    ep.actions["gripper"][:] = 1.0
    ep.observations["joint_positions"][:, 0] = np.arange(m, dtype=np.float32)
    for cam in ("image_wrist", "image_external"):
        ep.observations[cam][:, 0, 0, 0] = 0
    return ep


def with_idle(ep):
    """``ep`` with HEAD copies of its first frame before it, INSIDE copies of frame MID after that
    frame and TAIL copies of its last frame after it, commanding nothing; marked idle (pixel 255,
    joint number -1). Returns the arrays and the index (into the new episode) of every moving frame."""
    m = len(ep.timestamps)
    order = [0] * HEAD + list(range(MID + 1)) + [MID] * INSIDE + list(range(MID + 1, m)) + [m - 1] * TAIL
    idle = np.array([False] * len(order))
    idle[:HEAD] = True
    idle[HEAD + MID + 1 : HEAD + MID + 1 + INSIDE] = True
    idle[len(order) - TAIL :] = True
    n = len(order)
    ts = T0 + np.arange(n) / HZ
    obs = {k: v[order].copy() for k, v in ep.observations.items()}
    act = {k: v[order].copy() for k, v in ep.actions.items()}
    act["delta_ee"][idle] = 0.0
    obs["joint_positions"][idle, 0] = -1
    for cam in ("image_wrist", "image_external"):
        obs[cam][idle, 0, 0, 0] = 255
    caps = {k: ts + 0.005 for k in ep.observation_timestamps}
    k = np.arange(n * RAW_HZ // HZ)
    raw_ts = T0 + k / RAW_HZ
    force = np.zeros((len(k), 6), dtype=np.float32)
    force[:, 0] = k
    return dict(
        timestamps=ts,
        observations=obs,
        actions=act,
        observation_timestamps=caps,
        raw={"wrist_force": (force, raw_ts)},
        metadata=ep.metadata,
    ), np.flatnonzero(~idle)


@pytest.fixture(scope="module")
def version(tmp_path_factory):
    root = tmp_path_factory.mktemp("trim")
    synthesize(root / "raw", episodes=1, seed=5, faults="none")
    base = moving()
    arrays, moving_frames = with_idle(base)
    write_episode(root / "raw" / "episode_000000.h5", **arrays)
    plain = moving()
    plain.timestamps = T0 + np.arange(len(plain.timestamps)) / HZ
    write_episode(
        root / "raw" / "episode_000001.h5",
        timestamps=plain.timestamps,
        observations=plain.observations,
        actions=plain.actions,
        metadata=plain.metadata,
    )
    validate(root / "raw", out=root / "v1", run=RUN)
    return root, arrays, moving_frames


def _read(path: Path) -> dict:
    with h5py.File(path, "r") as f:
        return {
            "timestamps": f["timestamps"][()],
            "joint": f["observations/joint_positions"][()][:, 0],
            "pixels": {c: f[f"observations/{c}"][()][:, 0, 0, 0] for c in ("image_wrist", "image_external")},
            "caps": {c: f[f"observation_timestamps/{c}"][()] for c in f["observation_timestamps"]},
            "delta": f["actions/delta_ee"][()],
            "raw": f["raw/wrist_force/data"][()][:, 0],
            "raw_ts": f["raw/wrist_force/timestamps"][()],
        }


def test_idle_head_tail_and_inside_are_cut_in_every_stream(version, tmp_path):
    root, arrays, moving_frames = version
    before = (root / "v1" / "dataset.json").read_bytes()
    result = trim(root / "v1", out=tmp_path / "v2", inside=True, keep_pause_s=0.0, run=RUN)
    assert (root / "v1" / "dataset.json").read_bytes() == before
    cut = result.report["trim"]["episodes"]["episode_000000"]
    assert cut["frames_removed"] == HEAD + INSIDE + TAIL
    assert [(c["where"], c["frames"], c["seconds"]) for c in cut["cuts"]] == [
        ("head", HEAD, 3.0),
        ("inside", INSIDE, 5.0),
        ("tail", TAIL, 3.0),
    ]
    assert cut["seconds_removed"] == 11.0
    assert "episode_000001" not in result.report["trim"]["episodes"]  # moving throughout: untouched

    manifest = json.loads((tmp_path / "v2" / "dataset.json").read_text())
    parent = {e["id"]: e for e in json.loads(before)["episodes"]}
    entries = {e["id"]: e for e in manifest["episodes"]}
    assert set(entries) == set(parent)
    assert entries["episode_000000"]["hash"] != parent["episode_000000"]["hash"]
    assert entries["episode_000000"]["frames"] == len(moving_frames)
    assert entries["episode_000001"] == parent["episode_000001"]
    assert json.loads((tmp_path / "v2" / "trim.json").read_text())["episodes"]["episode_000000"] == cut
    assert manifest["sidecars"]["trim.json"]

    got = _read(tmp_path / "v2" / entries["episode_000000"]["source"]["path"])
    m = len(moving_frames)
    assert got["joint"].tolist() == list(range(m))  # every moving frame, in order, no idle one
    for cam, pixels in got["pixels"].items():
        assert (pixels == 0).all() and len(pixels) == m, cam
    assert (got["delta"] == 0.3).all()
    # the control clock stays regular: the head's cut starts it 3 s later, the inside cut closes up
    np.testing.assert_allclose(got["timestamps"], T0 + 3.0 + np.arange(m) / HZ, rtol=0, atol=1e-9)
    for caps in got["caps"].values():
        np.testing.assert_allclose(caps, got["timestamps"] + 0.005, rtol=0, atol=1e-9)
    # raw at 100 Hz: one sample kept at each end's tick; the inside's 5 s of samples gone, later ones 5 s earlier
    first, pause, resume, last = (
        HEAD * 10,
        (HEAD + MID + 1) * 10,
        (HEAD + MID + 1 + INSIDE) * 10,
        (len(arrays["timestamps"]) - TAIL - 1) * 10,
    )
    want = list(range(first, pause)) + list(range(resume, last + 1))
    assert got["raw"].astype(int).tolist() == want
    k = np.asarray(want, dtype=float)
    np.testing.assert_allclose(got["raw_ts"], T0 + k / RAW_HZ - np.where(k >= resume, 5.0, 0.0), rtol=0, atol=1e-9)
    assert cut["raw_removed"] == {"wrist_force": len(arrays["raw"]["wrist_force"][1]) - len(want)}


def test_ends_only_by_default_and_inside_keeps_a_bounded_pause(version, tmp_path):
    root, _arrays, _moving = version
    ends = trim(root / "v1", run=RUN).report["trim"]["episodes"]["episode_000000"]
    assert [(c["where"], c["frames"]) for c in ends["cuts"]] == [("head", HEAD), ("tail", TAIL)]
    kept = trim(root / "v1", inside=True, keep_pause_s=1.0, run=RUN).report["trim"]["episodes"]["episode_000000"]
    assert [(c["where"], c["frames"]) for c in kept["cuts"]] == [
        ("head", HEAD),
        ("inside", INSIDE - HZ),
        ("tail", TAIL),
    ]
    assert not (tmp_path / "v2").exists()


def test_options_refused():
    with pytest.raises(UsageError, match="--inside"):
        trim(Path("nowhere"), keep_pause_s=1.0)
    with pytest.raises(UsageError, match="0 or more"):
        trim(Path("nowhere"), inside=True, keep_pause_s=-1.0)


def test_plan_and_segments_are_pure_and_exact():
    assert plan_cuts([(0, 9)], 10, HZ, True, 0.5) == []  # idle throughout: left alone
    assert plan_cuts([(0, 2), (5, 20), (28, 29)], 30, HZ, False, 0.5) == [("head", 0, 2), ("tail", 28, 29)]
    assert plan_cuts([(5, 20)], 30, HZ, True, 0.5) == [("inside", 10, 20)]
    kept = np.ones(30, dtype=bool)
    kept[:3] = kept[10:21] = False
    segs = [
        {"label": "reach", "start": 0, "end": 12},
        {"label": "wait", "start": 11, "end": 19},
        {"label": "place", "start": 20, "end": 29},
    ]
    assert remap_segments(segs, kept) == [
        {"label": "reach", "start": 0, "end": 6},
        {"label": "place", "start": 7, "end": 15},
    ]
