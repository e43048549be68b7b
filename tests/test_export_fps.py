"""export --fps: a 30 Hz version exported at 10 Hz keeps every third frame, timestamps exact, and the
statistics describe exactly the exported frames; a rate that is not control_hz / k is refused."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from democli.errors import UsageError
from democli.formats.writer import write_episode
from democli.pipeline import RunOptions
from democli.pipeline.export import export
from democli.pipeline.validate import validate
from democli.synth import synthesize

RUN = RunOptions(workers=0, cache_dir=None)
T0 = 500.0


@pytest.fixture(scope="module")
def version_30hz(tmp_path_factory):
    """Two synthetic episodes put on a 30 Hz clock (the synthetic rate is 10 Hz): frame i at T0 + i / 30."""
    root = tmp_path_factory.mktemp("fps")
    synthesize(root / "raw", episodes=2, seed=4, faults="none")
    contract = root / "raw" / "contract.yaml"
    contract.write_text(
        contract.read_text()
        .replace("control_hz: 10", "control_hz: 30")
        .replace("duration_s: {min: 2.0, max: 30.0}", "duration_s: {min: 1.0, max: 30.0}")
    )
    truth = {}
    for path in sorted((root / "raw").glob("*.h5")):
        with h5py.File(path, "r") as f:
            n = len(f["timestamps"])
            ts = T0 + np.arange(n) / 30
            obs = {k: f[f"observations/{k}"][()] for k in f["observations"]}
            acts = {k: f[f"actions/{k}"][()] for k in f["actions"]}
            meta = f.attrs["metadata"]
        write_episode(
            path,
            timestamps=ts,
            observations=obs,
            actions=acts,
            metadata=meta,
            observation_timestamps={k: ts for k in obs if k.startswith("image_")},
        )
        truth[path.stem] = (ts, acts)
    validate(root / "raw", out=root / "v1", run=RUN)
    return root, truth


def test_30_to_10_hz_keeps_every_third_frame_with_exact_timestamps(version_30hz, tmp_path):
    root, truth = version_30hz
    result = export(root / "v1", to="robomimic", out=tmp_path / "e", fps=10, run=RUN)
    assert result.frames == sum(len(ts[::3]) for ts, _ in truth.values())
    doc = json.loads((tmp_path / "e" / "export.json").read_text())
    assert doc["rate"]["control_hz"] == 30 and doc["rate"]["fps"] == 10 and doc["rate"]["every"] == 3
    assert doc["options"]["fps"] == 10
    assert "10 Hz" in result.card
    all_actions = []
    with h5py.File(next((tmp_path / "e").glob("*.hdf5")), "r") as f:
        for demo in f["data"].values():
            ts, acts = truth[demo.attrs["democli_episode"]]
            want = np.concatenate([acts["delta_ee"], acts["gripper"]], axis=1)[::3]
            np.testing.assert_array_equal(demo["actions"][()], want)
            # the measured times, since the first frame: exactly frames 0, 3, 6, ... of the 30 Hz clock
            np.testing.assert_allclose(
                demo["timestamp_measured"][()], (ts[::3] - ts[0]).astype(np.float32), rtol=0, atol=0
            )
            np.testing.assert_allclose(ts[::3] - ts[0], np.arange(len(ts[::3])) / 10, rtol=0, atol=1e-9)
            assert demo.attrs["num_samples"] == len(ts[::3])
            all_actions.append(want)
    stats = json.loads((tmp_path / "e" / "export_stats.json").read_text())
    every = np.concatenate(all_actions).astype(np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], every.mean(axis=0), rtol=1e-6, atol=1e-7)
    assert stats["action"]["count"] == [len(every)]


def test_a_rate_that_is_not_a_whole_divisor_is_refused(version_30hz, tmp_path):
    root, _truth = version_30hz
    with pytest.raises(UsageError, match=r"--fps 12 does not divide the control rate 30 Hz.*15, 10"):
        export(root / "v1", to="robomimic", out=tmp_path / "e", fps=12, run=RUN)
    assert not (tmp_path / "e").exists()


def test_a_robomimic_sources_states_and_control_freq_follow_the_rate(tmp_path):
    # A robomimic file's own per-frame `states` travel with the demo: at --fps they keep the exported
    # frames (0, 2, 4, ...), and env_args' control_freq says the exported rate.
    from democli.infer import infer_contract
    from democli.synth import make_episode

    from reader_samples import robomimic_file

    path = robomimic_file(tmp_path / "demos.hdf5", [make_episode(3, i)[0] for i in range(2)])
    env = {"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 10}}
    with h5py.File(path, "r+") as f:
        f["data"].attrs["env_args"] = json.dumps(env)
        for name in f["data"]:
            n = f["data"][name].attrs["num_samples"]
            f["data"][name].create_dataset("states", data=np.arange(n * 2, dtype=np.float64).reshape(n, 2))
    draft = tmp_path / "c.yaml"
    draft.write_text(infer_contract(path).text)
    validate(path, contract=draft, out=tmp_path / "v1", run=RUN)
    export(tmp_path / "v1", to="robomimic", out=tmp_path / "rm", fps=5, run=RUN)
    with h5py.File(path, "r") as src, h5py.File(tmp_path / "rm" / "dataset.hdf5", "r") as f:
        assert json.loads(f["data"].attrs["env_args"])["env_kwargs"]["control_freq"] == 5
        for name in src["data"]:
            want = src["data"][name]["states"][()][::2]
            np.testing.assert_array_equal(f["data"][name]["states"][()], want)
            assert f["data"][name]["actions"].shape[0] == len(want)
