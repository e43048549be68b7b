"""synth and the canonical writer: determinism, clean episodes true to the contract, and
faults that sit exactly where faults.json says (and break nothing else nearby)."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from democli.errors import OutputExistsError, UsageError
from democli.formats.writer import write_episode
from democli.synth import FAULT_KINDS, make_episode, parse_faults, synthesize
from democli.synth.faults import DEFAULT_RATE, assign

CONTRACT_TEXT = resources.files("democli").joinpath("contracts", "tabletop-pick-place.yaml").read_text()
CONTRACT = yaml.safe_load(CONTRACT_TEXT)
HZ = CONTRACT["control_hz"]
PERIOD = 1.0 / HZ
MAX_GAP = CONTRACT["timestamps"]["max_gap_periods"] * PERIOD
MAX_SKEW = CONTRACT["timestamps"]["max_sync_skew_ms"] / 1000.0
EPISODES = len(FAULT_KINDS) + 2  # enough for `all` to place every kind once


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    one = synthesize(root / "w1", episodes=EPISODES, seed=7, faults="all", workers=1)
    two = synthesize(root / "w2", episodes=EPISODES, seed=7, faults="all", workers=2)
    return one, two


@pytest.fixture(scope="module")
def clean():
    return [make_episode(3, i)[0] for i in range(24)]


def _jerk(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Third divided differences on the real timestamps, no smoothing (the harsh reading)."""
    v = np.diff(p, axis=0) / np.diff(t)[:, None]
    tv = (t[1:] + t[:-1]) / 2
    a = np.diff(v, axis=0) / np.diff(tv)[:, None]
    ta = (tv[1:] + tv[:-1]) / 2
    return np.linalg.norm(np.diff(a, axis=0) / np.diff(ta)[:, None], axis=1)


def _rows(mask: np.ndarray) -> list[int]:
    mask = mask.reshape(len(mask), -1).any(axis=1)
    idx = np.flatnonzero(mask)
    return [int(idx[0]), int(idx[-1])] if len(idx) else []


# --- determinism and the folder ---------------------------------------------------------


def test_same_seed_gives_same_bytes_whatever_the_worker_count(runs):
    one, two = runs
    names = sorted(p.name for p in one.path.iterdir())
    assert names == sorted(p.name for p in two.path.iterdir())
    assert names[:2] == ["contract.yaml", "episode_000000.h5"] and "faults.json" in names
    assert len([n for n in names if n.endswith(".h5")]) == EPISODES
    for name in names:
        assert (one.path / name).read_bytes() == (two.path / name).read_bytes(), name
    assert not [p for p in one.path.parent.iterdir() if p.name.startswith(".")]


def test_a_different_seed_gives_different_episodes():
    a, _ = make_episode(0, 5)
    b, _ = make_episode(1, 5)
    assert not np.array_equal(a.observations["ee_pose"][:10], b.observations["ee_pose"][:10])


def test_contract_is_copied_verbatim(runs):
    assert (runs[0].path / "contract.yaml").read_text() == CONTRACT_TEXT


def test_all_injects_every_kind_once_with_its_code(runs):
    result = runs[0]
    truth = json.loads((result.path / "faults.json").read_text())
    assert truth["seed"] == 7 and truth["episodes"] == EPISODES
    faults = truth["faults"]
    assert faults == result.faults
    assert [f["episode"] for f in faults] == sorted(f["episode"] for f in faults)
    assert sorted(f["kind"] for f in faults) == sorted(FAULT_KINDS)
    for f in faults:
        assert set(f) == {"episode", "kind", "code", "key", "frames", "tolerance"}
        assert f["code"] == FAULT_KINDS[f["kind"]]
        assert f["tolerance"] == (3 if f["kind"] in ("idle_pause", "jerk") else 0)
        assert (f["frames"] is None) == (
            f["kind"]
            not in {
                "nan",
                "out_of_range",
                "quaternion_scale",
                "quaternion_invalid",
                "not_increasing",
                "gap",
                "capture_skew",
                "raw_gap",
                "idle_pause",
                "jerk",
            }
        )


def test_existing_output_is_refused(tmp_path):
    (tmp_path / "out").mkdir()
    with pytest.raises(OutputExistsError, match="already exists") as err:
        synthesize(tmp_path / "out", episodes=1)
    assert err.value.hint == "choose another folder"


def test_bad_arguments_are_usage_errors(tmp_path):
    with pytest.raises(UsageError):
        synthesize(tmp_path / "a", episodes=-1)
    with pytest.raises(UsageError):
        synthesize(tmp_path / "b", episodes=1, workers=0)
    with pytest.raises(UsageError, match="unknown fault kind"):
        synthesize(tmp_path / "c", episodes=1, faults="bogus")
    assert not list(tmp_path.iterdir())


# --- the fault spec ---------------------------------------------------------------------


def test_parse_faults_accepts_the_documented_forms():
    assert parse_faults("none") == {} and parse_faults("") == {}
    assert parse_faults("all") == {k: DEFAULT_RATE for k in FAULT_KINDS}
    assert parse_faults("nan=0.1, gap=0.2") == {"nan": 0.1, "gap": 0.2}
    assert parse_faults("nan,jerk") == {"nan": DEFAULT_RATE, "jerk": DEFAULT_RATE}
    assert parse_faults("nan=1") == {"nan": 1.0}


@pytest.mark.parametrize(
    "spec, message",
    [
        ("banana", "unknown fault kind 'banana'"),
        ("nan=x", "must be a number in \\(0, 1\\], got 'x'"),
        ("nan=0", "got '0'"),
        ("nan=-0.1", "got '-0.1'"),
        ("nan=1.5", "got '1.5'"),
        ("nan=", "got ''"),
        ("nan=nan", "got 'nan'"),
        ("nan=0.6,gap=0.6", "add up to 1.2"),
        ("nan,nan", "given twice"),
        ("all,nan", "cannot be combined"),
    ],
)
def test_parse_faults_rejects_with_a_clear_message(spec, message):
    with pytest.raises(UsageError, match=message):
        parse_faults(spec)


def test_unknown_kind_hint_lists_the_kinds():
    with pytest.raises(UsageError) as err:
        parse_faults("banana")
    assert "idle_pause" in err.value.hint


def test_assignment_follows_rates_and_the_seed():
    kinds = assign("nan=0.5,gap=0.5", parse_faults("nan=0.5,gap=0.5"), 200, seed=1)
    assert set(kinds) == {"nan", "gap"} and 60 < kinds.count("nan") < 140
    assert kinds == assign("nan=0.5,gap=0.5", {"nan": 0.5, "gap": 0.5}, 200, seed=1)
    assert assign("none", {}, 10, seed=1) == [None] * 10
    few = assign("all", parse_faults("all"), 10, seed=1)  # too few: rates instead
    assert len(few) == 10 and set(few) - {None} <= set(FAULT_KINDS)
    many = assign("all", parse_faults("all"), 40, seed=1)
    assert sorted(k for k in many if k) == sorted(FAULT_KINDS)


# --- clean episodes ---------------------------------------------------------------------


def test_clean_episodes_match_the_contract(clean):
    for ep in clean:
        t = ep.timestamps
        for group, arrays in (("observations", ep.observations), ("actions", ep.actions)):
            assert set(arrays) == set(CONTRACT[group])
            for key, spec in CONTRACT[group].items():
                assert arrays[key].shape == (len(t), *spec["shape"]), key
                assert arrays[key].dtype == np.dtype(spec["dtype"]), key
        joints = ep.observations["joint_positions"]
        lo, hi = CONTRACT["observations"]["joint_positions"]["range"]
        assert lo + 0.5 < joints.min() and joints.max() < hi - 0.5
        assert set(np.unique(ep.actions["gripper"]).tolist()) == {0.0, 1.0}
        assert np.abs(ep.actions["delta_ee"]).max() < 0.9
        assert np.isfinite(ep.actions["delta_ee"]).all()
        norms = np.linalg.norm(ep.observations["ee_pose"][:, 3:7].astype(np.float64), axis=1)
        assert np.abs(norms - 1.0).max() < 1e-5


def test_clean_clock_is_jittered_10hz_on_an_epoch_scale(clean):
    for ep in clean:
        t = ep.timestamps
        assert t.dtype == np.float64 and 1.69e9 < t[0] < 1.75e9
        assert (np.diff(t) > 0).all()
        nominal = ep.t0 + np.arange(len(t)) / HZ
        assert np.abs(t - nominal).max() <= 0.002 + 1e-6
        assert np.abs(t - nominal).max() > 0.001  # it really is jittered
        assert 6.0 <= t[-1] - t[0] <= 15.0
        for key in ("image_wrist", "image_external"):
            skew = ep.observation_timestamps[key] - t
            assert 0.002 <= skew.min() and skew.max() <= 0.009 < MAX_SKEW
        force, stamps = ep.raw["wrist_force"]
        assert force.shape == (len(stamps), 6) and force.dtype == np.float32
        assert stamps[0] < t[0] and stamps[-1] > t[-1]
        assert np.abs(np.diff(stamps) - 0.01).max() <= 0.002 + 1e-6


def test_noise_free_path_and_observed_poses_are_smooth(clean):
    limit = CONTRACT["quality"]["max_jerk"]
    for ep in clean:
        assert _jerk(ep.truth_position, ep.timestamps).max() < limit / 2.5
        observed = ep.observations["ee_pose"][:, :3].astype(np.float64)
        assert _jerk(observed, ep.timestamps).max() < limit / 2.5
        noise = observed - ep.truth_position
        assert 0.0001 < noise.std() < 0.0003


def test_a_30hz_episode_moves_as_smoothly_as_a_10hz_one():
    ep, _ = make_episode(3, 0, "control_rate")
    assert abs(np.median(np.diff(ep.timestamps)) - 1 / 30) < 0.001
    # The same 0.2 mm sensor noise: only the noise-free path is judged here, since an
    # unsmoothed third difference at 30 Hz amplifies that noise 27 times more than at 10 Hz.
    assert _jerk(ep.truth_position, ep.timestamps).max() < CONTRACT["quality"]["max_jerk"] / 2.5


def test_clean_episodes_never_idle_for_long(clean):
    for ep in clean:
        still = np.linalg.norm(np.diff(ep.truth_position, axis=0), axis=1) < 0.001
        quiet = np.abs(ep.actions["delta_ee"][:-1]).max(axis=1) < 0.05
        idle = np.r_[still & quiet, False]
        longest, run = 0, 0
        for flag in idle.tolist():
            run = run + 1 if flag else 0
            longest = max(longest, run)
        assert longest * PERIOD < 1.5


def test_metadata_looks_like_a_real_collection(clean):
    allowed = CONTRACT["metadata"]["allowed"]["task_variant"]
    for ep in clean:
        m = ep.metadata
        assert set(CONTRACT["metadata"]["required"]) <= set(m)
        assert m["task_id"] == "tabletop-pick-place" and m["task_variant"] in allowed
        assert m["object_id"].split("_")[0] == m["task_variant"].split("_")[1]
        assert m["session_id"].startswith(m["operator_id"] + "-s")
        assert m["environment_config"] in ("table_a", "table_b", "table_c")
        assert (m["failure_mode"] is None) == m["success"]
    assert len({ep.metadata["operator_id"] for ep in clean}) == 5


def test_images_show_the_scene_and_change_over_the_episode(clean):
    ep = clean[0]
    for key in ("image_wrist", "image_external"):
        frames = ep.observations[key]
        assert frames.std() > 5.0
        assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 1.0
        assert np.abs(frames[1].astype(int) - frames[2].astype(int)).max() > 0  # sensor noise


# --- faults in the written files --------------------------------------------------------


def test_every_fault_is_where_the_ground_truth_says(runs):
    result = runs[0]
    for rec in result.faults:
        _check_fault(result.path / f"{rec['episode']}.h5", rec)


def _check_fault(path: Path, rec: dict) -> None:
    kind, frames = rec["kind"], rec["frames"]
    if kind == "corrupt":
        with pytest.raises(OSError):
            h5py.File(path, "r")
        return
    with h5py.File(path, "r") as f:
        t = f["timestamps"][()]
        obs, act = f["observations"], f["actions"]
        metadata = f.attrs["metadata"]
        if kind == "metadata_invalid":
            assert metadata == "{not json"
            return
        meta = json.loads(metadata)
        if kind == "empty":
            assert len(t) == 0 and obs["ee_pose"].shape == (0, 7)
            assert f["raw/wrist_force/data"].shape == (0, 6)
            return
        dt = np.diff(t)
        if kind not in ("not_increasing", "gap", "frame_drop", "control_rate"):
            assert dt.min() > 0 and dt.max() < MAX_GAP, kind
        if kind == "external_link":
            link = obs.get("joint_positions", getlink=True)
            assert isinstance(link, h5py.ExternalLink) and link.filename == "../outside.h5"
        elif kind == "unequal_length":
            assert len(act["gripper"]) == len(t) - 1
        elif kind == "missing_key":
            assert "gripper" not in act
        elif kind == "wrong_shape":
            assert obs["joint_positions"].shape == (len(t), 6)
        elif kind == "wrong_dtype":
            assert obs["joint_positions"].dtype == np.float64
        elif kind == "unexpected_key":
            assert obs["extra_sensor"].shape == (len(t), 3) and obs["extra_sensor"].dtype == np.float32
        elif kind == "nan":
            assert _rows(np.isnan(act["delta_ee"][()])) == frames
        elif kind == "out_of_range":
            assert _rows(np.abs(obs["joint_positions"][()]) > 3.2) == frames
        elif kind == "saturation":
            delta = act["delta_ee"][()]
            assert np.isfinite(delta).all() and np.abs(delta).max() == 1.0
            assert (np.abs(delta) == 1.0).mean(axis=0).min() > 0.2
        elif kind in ("quaternion_scale", "quaternion_invalid"):
            dev = np.abs(np.linalg.norm(obs["ee_pose"][:, 3:7].astype(np.float64), axis=1) - 1.0)
            assert _rows(dev > 1e-3) == frames
            assert abs(dev.max() - (0.03 if kind == "quaternion_scale" else 0.5)) < 1e-3
        elif kind == "not_increasing":
            assert (np.flatnonzero(dt <= 0) + 1).tolist() == frames[:1]
            assert dt.max() < MAX_GAP
        elif kind == "gap":
            assert (np.flatnonzero(dt > MAX_GAP) + np.array([0, 1])).tolist() == frames
            expected = round((t[-1] - t[0]) * HZ) + 1
            assert (expected - len(t)) / expected < CONTRACT["quality"]["max_frame_drop"]
        elif kind == "frame_drop":
            assert dt.max() < MAX_GAP and dt.min() > 0
            expected = round((t[-1] - t[0]) * HZ) + 1
            assert (expected - len(t)) / expected > 0.05
            assert ((dt > 1.5 * PERIOD) & (dt[np.r_[1 : len(dt), 0]] > 1.5 * PERIOD)).sum() == 0
        elif kind == "duration":
            assert len(t) == 15 and t[-1] - t[0] < CONTRACT["duration_s"]["min"]
            stamps = f["raw/wrist_force/timestamps"][()]
            assert stamps[0] < t[0] and t[-1] < stamps[-1] < t[-1] + 0.1
        elif kind == "capture_skew":
            skew = f["observation_timestamps/image_wrist"][()] - t
            assert _rows(np.abs(skew) > MAX_SKEW) == frames
        elif kind == "raw_gap":
            gaps = np.flatnonzero(np.diff(f["raw/wrist_force/timestamps"][()]) > 0.02)
            assert (gaps + np.array([0, 1])).tolist() == frames
        elif kind == "idle_pause":
            a, b = frames
            assert b - a + 1 == 40
            assert not act["delta_ee"][a : b + 1].any()
            assert np.ptp(obs["ee_pose"][a : b + 1, :3], axis=0).max() < 0.002
            assert len(np.unique(act["gripper"][a : b + 1])) == 1
            assert np.abs(act["delta_ee"][a - 3]).max() > 0 and np.abs(act["delta_ee"][b + 2]).max() > 0
        elif kind == "control_rate":
            assert abs(np.median(dt) - 1 / 30) < 0.001 and dt.min() > 0
            assert len(obs["image_wrist"]) == len(act["delta_ee"]) == len(t)
        elif kind == "jerk":
            (k, _) = frames
            x = obs["ee_pose"][:, 0].astype(np.float64)
            assert abs(abs(x[k] - (x[k - 1] + x[k + 1]) / 2) - 0.03) < 0.005
        elif kind == "metadata_missing":
            assert "operator_id" not in meta
        elif kind == "metadata_not_allowed":
            assert meta["task_variant"] == "pick_banana"
        if kind not in ("jerk", "control_rate", "not_increasing"):
            pose = obs["ee_pose"][:, :3].astype(np.float64)
            assert _jerk(pose, t).max() < CONTRACT["quality"]["max_jerk"], kind


# --- the writer -------------------------------------------------------------------------


def _arrays(frames: int = 20):
    rng = np.random.default_rng(0)
    return dict(
        timestamps=1.7e9 + np.arange(frames) * 0.1,
        observations={
            "image": rng.integers(0, 255, (frames, 16, 16, 3), dtype=np.uint8),
            "depth": rng.random((frames, 16, 16), dtype=np.float32),
            "state": rng.random((frames, 7), dtype=np.float32),
        },
        actions={"a": rng.random((frames, 2), dtype=np.float32)},
    )


def test_writer_layout_storage_and_metadata(tmp_path):
    path = tmp_path / "ep.h5"
    data = _arrays()
    write_episode(
        path,
        **data,
        metadata={"b": 1, "a": "é"},
        observation_timestamps={"image": data["timestamps"] + 0.005},
        raw={"force": (np.zeros((50, 6), np.float32), 1.7e9 + np.arange(50) * 0.01)},
        compression_level=6,
    )
    with h5py.File(path, "r") as f:
        assert f["timestamps"].dtype == np.float64
        for key in ("image", "depth"):
            d = f["observations"][key]
            assert d.chunks == (1, *d.shape[1:]) and d.compression == "gzip"
            assert d.compression_opts == 6 and d.shuffle
        for name in (
            "observations/state",
            "actions/a",
            "observation_timestamps/image",
            "raw/force/data",
            "raw/force/timestamps",
        ):
            assert f[name].chunks is None and f[name].compression is None, name
        assert f.attrs["metadata"] == '{"a": "\\u00e9", "b": 1}'
        assert h5py.check_string_dtype(f.attrs.get_id("metadata").dtype).encoding == "utf-8"
    assert [p.name for p in tmp_path.iterdir()] == ["ep.h5"]


def test_writer_variants_for_seeds_and_fault_injection(tmp_path):
    data = _arrays(0)
    data["actions"] = np.zeros((0, 7), np.float32)
    data["observations"]["link"] = h5py.ExternalLink("../outside.h5", "/data")
    write_episode(tmp_path / "a.h5", **data, metadata="{not json")
    write_episode(tmp_path / "b.h5", **_arrays(), metadata=None)
    with h5py.File(tmp_path / "a.h5", "r") as f:
        assert isinstance(f["actions"], h5py.Dataset) and f["actions"].shape == (0, 7)
        assert f["observations/image"].shape == (0, 16, 16, 3)
        assert isinstance(f["observations"].get("link", getlink=True), h5py.ExternalLink)
        assert f.attrs["metadata"] == "{not json"
    with h5py.File(tmp_path / "b.h5", "r") as f:
        assert "metadata" not in f.attrs


def test_writer_same_content_same_bytes(tmp_path):
    write_episode(tmp_path / "a.h5", **_arrays(), metadata={"x": 1})
    write_episode(tmp_path / "b.h5", **_arrays(), metadata={"x": 1})
    assert (tmp_path / "a.h5").read_bytes() == (tmp_path / "b.h5").read_bytes()
