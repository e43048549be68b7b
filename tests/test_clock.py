"""The one clock policy end to end: what validate keeps with a clock warning, clean repairs
(resample onto the grid, or retime a regular clock at another rate) and export then accepts;
export fails loudly when it would leave out more than its stated share."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import CONTRACT, shared_data
from democli.checks.timing import clock_verdict
from democli.errors import InputError
from democli.formats.writer import write_episode
from democli.pipeline import RunOptions
from democli.pipeline.clean import clean
from democli.pipeline.validate import validate
from democli.synth import make_episode, write_one

RUN = RunOptions(workers=0, cache_dir=None)
SEED = 3


def _interp(t_new, t_old, arr):
    flat = arr.reshape(len(arr), -1).astype(np.float64)
    out = np.stack([np.interp(t_new, t_old, flat[:, d]) for d in range(flat.shape[1])], axis=1)
    return out.reshape((len(t_new),) + arr.shape[1:]).astype(arr.dtype)


def jittered(folder: Path, index: int, rng, gap_after: int | None = 60, gap: float = 0.25):
    """Episode ``index`` as a wall-clock recorder writes it: steps jitter by +-30 ms, one step of
    ``gap`` s; every continuous signal is the original motion sampled at those stamps, joint 0 is
    sin(t), the quaternion turns at 0.3 rad/s about z, the gripper opens at 5 s."""
    ep, _ = make_episode(SEED, index)
    ts = ep.timestamps
    steps = np.full(len(ts) - 1, 0.1) + rng.uniform(-0.03, 0.03, len(ts) - 1)
    if gap_after is not None:
        steps[gap_after] = gap
    wall = ts[0] + np.concatenate([[0.0], np.cumsum(steps)])
    rel = wall - wall[0]
    span = np.clip(wall, ts[0], ts[-1])
    obs = {k: _interp(span, ts, v) if v.dtype.kind == "f" else v for k, v in ep.observations.items()}
    obs["joint_positions"][:, 0] = np.sin(rel).astype(np.float32)
    a = 0.3 * rel
    obs["ee_pose"][:, 3:7] = np.stack(
        [np.zeros_like(a), np.zeros_like(a), np.sin(a / 2), np.cos(a / 2)], axis=1
    ).astype(np.float32)
    acts = {k: _interp(span, ts, v) for k, v in ep.actions.items()}
    acts["gripper"] = (rel >= 5.0).astype(np.float32)[:, None]
    data, stamps = ep.raw["wrist_force"]
    write_episode(
        folder / f"episode_{index:06d}.h5",
        timestamps=wall,
        observations=obs,
        actions=acts,
        metadata=ep.metadata,
        observation_timestamps={k: wall + 0.005 for k in ep.observation_timestamps},
        raw={"wrist_force": (data, stamps - ts[0] + wall[0])},
    )
    return wall, obs, acts


@pytest.fixture()
def raw(tmp_path) -> Path:
    folder = tmp_path / "raw"
    folder.mkdir()
    for i in (0, 2):
        write_one(folder, SEED, i)
    shutil.copy(CONTRACT, folder / "contract.yaml")
    return folder


def test_resample_puts_the_control_stream_on_the_grid_and_export_accepts_it(raw, tmp_path):
    wall, obs, acts = jittered(raw, 1, np.random.default_rng(0))
    report = validate(raw, out=tmp_path / "v1", run=RUN).report
    assert {(f["code"], f["episode"]) for f in report["findings"]} == {
        ("T102", "episode_000001"),
        ("T103", "episode_000001"),
    }
    assert clock_verdict(wall, 10.0, 2.0)["repair"] == "resample"  # export would refuse it
    result = clean(tmp_path / "v1", out=tmp_path / "v2", repairs=("resample",), run=RUN)
    assert result.removed == []
    grid = wall[0] + np.arange(int(np.floor((wall[-1] - wall[0]) * 10 + 1e-6)) + 1) / 10.0
    nearest = np.min(np.abs(grid[:, None] - wall[None, :]), axis=1).max() * 1000
    assert result.report["clock"] == {
        "resampled": {"episode_000001": round(nearest, 3)},
        "retimed": {},
        "worst_discrepancy_ms": round(nearest, 3),
        "refused": [],
    }
    account = result.report["repaired"]["episode_000001"]["resample"]["control"]
    assert account["finding"] == "T102" and account["frames_after"] == len(grid)
    with h5py.File(tmp_path / "v2" / "episodes" / "episode_000001.h5") as f:
        ts = f["timestamps"][()]
        joints, pose = f["observations/joint_positions"][()], f["observations/ee_pose"][()]
        gripper, image = f["actions/gripper"][()], f["observations/image_wrist"][()]
        capture = f["observation_timestamps/image_wrist"][()]
    np.testing.assert_array_equal(ts, grid)
    assert clock_verdict(ts, 10.0, 2.0) is None  # export accepts it now
    rel = ts - ts[0]
    assert np.abs(joints[:, 0] - np.sin(rel)).max() < 5e-3  # linear
    q = pose[:, 3:7].astype(np.float64)
    assert np.abs(np.linalg.norm(q, axis=1) - 1).max() < 1e-6  # slerp stays a rotation
    assert np.abs(2 * np.arctan2(q[:, 2], q[:, 3]) - 0.3 * rel).max() < 1e-4
    held = wall[np.clip(np.searchsorted(wall, ts, side="right") - 1, 0, None)] - wall[0] >= 5.0
    np.testing.assert_array_equal(gripper[:, 0], held.astype(np.float32))  # binary: held, never 0.5
    pick = [int(np.argmin(np.abs(wall - t))) for t in ts]  # images: the nearest frame
    np.testing.assert_array_equal(image, obs["image_wrist"][pick])
    np.testing.assert_allclose(capture, wall[pick] + 0.005)
    again = validate(tmp_path / "v2", run=RUN).report
    # the raw force stream was resampled into observations too (S104 until the contract declares it);
    # the nearest image of a tick may be up to half a jittered step away: T105 says so, truthfully
    assert {f["code"] for f in again["findings"]} == {"S104", "T105"}
    assert {f["episode"] for f in again["findings"] if f["code"] == "T105"} == {"episode_000001"}


def test_a_gap_beyond_the_bound_is_not_bridged(raw, tmp_path):
    jittered(raw, 1, np.random.default_rng(0), gap=0.45)
    validate(raw, out=tmp_path / "v1", run=RUN)
    result = clean(tmp_path / "v1", repairs=("resample",), max_bridge_s=0.4, run=RUN)
    assert [(r["episode"], r["codes"]) for r in result.removed] == [("episode_000001", ["T102"])]
    assert (
        "a step of 0.450 s after frame 60 is longer than the 0.4 s the resample may bridge"
        in result.removed[0]["message"]
    )
    assert result.report["clock"]["refused"] == ["episode_000001"]
    # the default bound (5 periods, 0.5 s) bridges it
    assert clean(tmp_path / "v1", repairs=("resample",), run=RUN).removed == []


def test_a_regular_clock_at_another_rate_is_named_and_retimed(raw, tmp_path):
    """18 Hz stamps where 20 Hz is declared, every frame present: T109, not frame drops; retime
    rebuilds the stamps from the frame index and the episode is then clean."""
    ep, _ = make_episode(SEED, 1)
    stamps = ep.timestamps[0] + np.arange(len(ep.timestamps)) / 9.0  # 10% slow, in a 10 Hz dataset
    write_episode(
        raw / "episode_000001.h5",
        timestamps=stamps,
        observations=ep.observations,
        actions=ep.actions,
        metadata=ep.metadata,
        observation_timestamps={k: stamps + 0.005 for k in ep.observation_timestamps},
        raw=ep.raw,
    )
    report = validate(raw, out=tmp_path / "v1", run=RUN).report
    assert [(f["code"], f["episode"]) for f in report["findings"]] == [("T109", "episode_000001")]
    assert "9.00 Hz in regular steps" in report["findings"][0]["message"]
    assert clean(tmp_path / "v1", repairs=("resample",), run=RUN).report["clock"]["resampled"] == {}
    result = clean(tmp_path / "v1", out=tmp_path / "v2", repairs=("retime",), run=RUN)
    shift = round(float((len(stamps) - 1) * (1 / 9.0 - 1 / 10.0)), 6)
    assert result.report["clock"]["retimed"] == {"episode_000001": shift}
    with h5py.File(tmp_path / "v2" / "episodes" / "episode_000001.h5") as f:
        np.testing.assert_allclose(f["timestamps"][()], stamps[0] + np.arange(len(stamps)) / 10.0, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(f["observations/joint_positions"][()], ep.observations["joint_positions"])
    assert validate(tmp_path / "v2", run=RUN).report["findings"] == []


def test_export_fails_loudly_over_its_refused_share(raw, tmp_path):
    from democli.pipeline.export import export
    from democli.pipeline.split import split

    rng = np.random.default_rng(1)
    for i in (1, 3, 4):
        jittered(raw, i, rng)
    for i in (5, 6, 7):
        write_one(raw, SEED, i)
    validate(raw, out=tmp_path / "v1", run=RUN)
    split(tmp_path / "v1", out=tmp_path / "v2", ratios="train=1,val=0,test=0", run=RUN)
    with pytest.raises(InputError) as err:
        export(tmp_path / "v2", to="robomimic", out=tmp_path / "out", run=RUN)
    assert "3 episode(s) are off the 10 Hz export clock (3 of 8, over the --max-refused share 0.1)" in err.value.message
    assert "democli clean --repair resample" in err.value.hint
    assert not (tmp_path / "out").exists()
    kept = export(tmp_path / "v2", to="robomimic", out=tmp_path / "out", max_refused=0.5, run=RUN)
    assert sorted(f["episode"] for f in kept.report["findings"]) == [
        "episode_000001",
        "episode_000003",
        "episode_000004",
    ]
    # clean's resample, then the default share: every episode goes out
    clean(tmp_path / "v2", out=tmp_path / "v3", repairs=("resample",), run=RUN)
    full = export(tmp_path / "v3", to="robomimic", out=tmp_path / "out3", run=RUN)
    assert full.report["findings"] == []
    assert len(json.loads((tmp_path / "out3" / "episode_map.json").read_text())["episodes"]) == 8


def test_the_dobot_sample_goes_through_clean_to_the_export_clock(tmp_path):
    """The real Dobot CR5 sample (10 Hz declared, wall-clock stamps, drops, gaps): validate drops
    4 episodes for T103 and export would refuse every one; resample keeps all 10 on the grid."""
    from democli.exporters.vectors import clock_problem
    from democli.infer import infer_contract
    from democli.formats import open_input, open_episode
    from democli.contract import load_contract

    sample = shared_data("lerobot/dobot_cr5_v21")
    text = infer_contract(sample).text
    # the camera travels on the LeRobot reader's video path, not this test's business
    text = (
        "\n".join(
            line
            for line in text.splitlines()
            if "images.top" not in line and not line.startswith("  top:") and line != "cameras:"
        )
        + "\n"
    )
    contract = tmp_path / "c.yaml"
    contract.write_text(text)
    report = validate(sample, contract=contract, out=tmp_path / "v1", run=RUN).report
    codes = sorted({f["code"] for f in report["findings"]})
    assert "T103" in codes and "T102" in codes
    assert len(clean(tmp_path / "v1", run=RUN).removed) == 4
    result = clean(tmp_path / "v1", out=tmp_path / "v2", repairs=("resample",), run=RUN)
    assert result.removed == [] and len(result.report["clock"]["resampled"]) == 10
    assert 0 < result.report["clock"]["worst_discrepancy_ms"] < 150
    c = load_contract(tmp_path / "v2" / "contract.yaml")
    inp = open_input(tmp_path / "v2")
    for ref in inp.refs:
        with open_episode(inp.root, ref, c) as ep:
            assert clock_problem(np.asarray(ep.read("timestamps")), c.control_hz, c.max_gap_periods) is None
    again = validate(tmp_path / "v2", run=RUN).report
    assert not [f for f in again["findings"] if f["code"] in ("T101", "T102", "T103", "T108", "T109", "T110")]
