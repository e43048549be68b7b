"""contract infer: a draft contract a fresh user can validate with, unedited, on real and synthetic data."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest

from conftest import CONTRACT, ROOT, shared_data
from reader_samples import edit_info, robomimic_file
from democli.contract import load_contract, parse_contract
from democli.errors import ContractError, InputError, UsageError
from democli.infer import _name, infer_contract, role, round_out
from democli.pipeline import RunOptions
from democli.pipeline.validate import validate
from democli.synth import make_episode

RUN = RunOptions(workers=1, cache_dir=None)
DOBOT = "lerobot/dobot_cr5_v21"


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "democli", *map(str, args)],
        check=False,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(ROOT / "src"), "PATH": ""},
    )


def _draft(tmp_path, path, **kw):
    out = tmp_path / "draft.yaml"
    out.write_text(infer_contract(path, **kw).text)
    return out, load_contract(out)


def _codes(report, prefix=""):
    return sorted({(f["code"], f["key"]) for f in report["findings"] if f["code"].startswith(prefix)})


def _dobot_copy(tmp_path, videos: bool = False):
    """The real Dobot sample, writable (videos left out unless asked: they are 23 MB)."""
    folder = tmp_path / "dobot"
    shutil.copytree(shared_data(DOBOT), folder, ignore=None if videos else shutil.ignore_patterns("videos"))
    for p in folder.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    return folder


def _rename_feature(folder, old, new):
    import pyarrow.parquet as pq

    edit_info(folder, lambda info: info["features"].__setitem__(new, info["features"].pop(old)))
    for f in sorted((folder / "data").rglob("*.parquet")):
        table = pq.read_table(f)
        pq.write_table(table.rename_columns([new if c == old else c for c in table.column_names]), f)


# ------------------------------------------------------------------ 1. roles


@pytest.mark.parametrize(
    "native, presented, want",
    [
        ("actions", "observations/actions", "actions"),
        ("action", "actions/action", "actions"),
        ("action_joint", "observations/action_joint", "actions"),
        ("action.gripper", "actions/gripper", "actions"),
        ("observation.state", "observations/state", "observations"),
        ("observation.actions_prev", "observations/actions_prev", "observations"),
        ("state", "observations/state", "observations"),
        ("qpos", "observations/qpos", "observations"),
        ("qvel", "observations/qvel", "observations"),
        ("eef_pos", "observations/eef_pos", "observations"),
        ("joint_positions", "observations/joint_positions", "observations"),
        ("obs/image", "observations/image", "observations"),
        (None, "actions/delta_ee", "actions"),
    ],
)
def test_roles_follow_lerobot_conventions_and_common_names(native, presented, want):
    assert role(native, presented) == want


def test_a_lerobot_feature_called_actions_becomes_an_action(tmp_path):
    folder = _dobot_copy(tmp_path)
    _rename_feature(folder, "action", "actions")
    path, c = _draft(tmp_path, folder)
    assert list(c.actions) == ["actions"] and c.actions["actions"].source == "actions"
    assert "actions" not in c.observations and list(c.observations) == ["state"]
    report = validate(folder, contract=path, run=RUN).report
    assert _codes(report, "S") == []
    assert ("S104", "observations/actions") not in _codes(report)


def test_no_action_at_all_is_exit_2_naming_what_was_found(tmp_path):
    ep, _ = make_episode(3, 0)
    path = tmp_path / "obs_only.hdf5"
    with h5py.File(path, "w") as f:
        f.create_dataset("timestamps", data=ep.timestamps)
        f.create_dataset("observations/joint_positions", data=ep.observations["joint_positions"])
    with pytest.raises(InputError, match=r"no action key to put in a contract; found observations/joint_positions"):
        infer_contract(path)
    proc = _cli("contract", "infer", path)
    assert proc.returncode == 2 and "source:" in proc.stderr and "Traceback" not in proc.stderr


# ------------------------------------------------------------------ 2. names


@pytest.mark.parametrize(
    "folder, want",
    [
        ("00-sample", "dataset-00-sample"),
        ("2024-05-01", "dataset-2024-05-01"),
        ("07-export-rlds", "dataset-07-export-rlds"),
        ("my data", "my-data"),
        ("bridge", "bridge"),
        ("_x", "_x"),
    ],
)
def test_a_valid_contract_name_from_any_folder(tmp_path, clean_sample, folder, want):
    assert _name(tmp_path / folder) == want
    parse_contract(
        f"contract: {want}\nversion: 0.1.0\ncontrol_hz: 10\nobservations: {{q: {{shape: [1], dtype: "
        "float32}}\nactions: {a: {shape: [1], dtype: float32}}\n"
    )


def test_infer_on_a_digit_named_folder_validates(tmp_path, clean_sample):
    folder = tmp_path / "00-sample"
    folder.mkdir()
    for f in sorted(clean_sample.glob("*.h5"))[:3]:
        shutil.copy(f, folder / f.name)
    proc = _cli("contract", "infer", folder)
    assert proc.returncode == 0, proc.stderr
    assert 'contract: "dataset-00-sample"' in proc.stdout
    (tmp_path / "c.yaml").write_text(proc.stdout)
    assert _cli("validate", folder, "--contract", tmp_path / "c.yaml", "--no-cache").returncode in (0, 1)


def test_an_invalid_name_says_what_a_valid_name_is(tmp_path):
    with pytest.raises(UsageError, match="starts with a letter or '_'"):
        infer_contract(tmp_path, name="00-x")


# ------------------------------------------------------------------ 3. declared rate and robot


def test_fps_and_robot_type_come_from_info_json(tmp_path):
    path, c = _draft(tmp_path, shared_data(DOBOT))
    assert c.control_hz == 10 and c.robot == {"platform": "cr5"}
    assert "declared in meta/info.json" in path.read_text()


def test_a_declared_rate_the_timestamps_disagree_with_is_kept_and_said(tmp_path):
    folder = _dobot_copy(tmp_path)
    edit_info(folder, lambda info: info.update(fps=20, robot_type="unknown"))
    path, c = _draft(tmp_path, folder)
    text = path.read_text()
    assert c.control_hz == 20 and c.robot == {"platform": "unknown"}
    assert "# CONFIRM: the timestamps' median step gives 10 Hz, not the declared 20" in text


def test_robomimic_rate_and_robot_from_env_args(tmp_path):
    path = robomimic_file(tmp_path / "demos.hdf5", [make_episode(3, i)[0] for i in range(2)])
    with h5py.File(path, "r+") as f:
        f["data"].attrs["env_args"] = json.dumps(
            {"env_name": "Lift", "type": 1, "env_kwargs": {"robots": ["Panda"], "control_freq": 20}}
        )
    text, c = _draft(tmp_path, path)
    assert c.control_hz == 20 and c.robot == {"platform": "Panda"}
    assert "# environment: Lift (from env_args)" in text.read_text()


# ------------------------------------------------------------------ 4. per-dimension ranges, saturation, quaternions


def _canonical_with(tmp_path, n, edit):
    """n synthetic canonical episodes, each edited by edit(index, episode) before writing."""
    from democli.formats.writer import write_episode

    folder = tmp_path / "raw"
    folder.mkdir()
    for i in range(n):
        ep, _ = make_episode(5, i)
        edit(i, ep)
        write_episode(
            folder / f"episode_{i:06d}.h5",
            timestamps=ep.timestamps,
            observations=ep.observations,
            actions=ep.actions,
            metadata=ep.metadata,
        )
    return folder


def test_ranges_are_per_dimension_and_a_pinned_joint_stays_visible(tmp_path):
    def edit(i, ep):
        q = ep.observations["joint_positions"]
        lim = float(np.quantile(q[:, 2], 0.65))
        q[:, 2] = np.minimum(q[:, 2], lim).astype(q.dtype)  # joint 2 pinned at its limit in 35% of frames
        ep.observations["joint_positions"] = q
        grip = np.linspace(0, 40, len(q), dtype=np.float32)[:, None]
        ep.actions["delta_ee"] = np.concatenate([ep.actions["delta_ee"][:, :5], grip], axis=1)

    folder = _canonical_with(tmp_path, 4, edit)
    path, c = _draft(tmp_path, folder)
    q = c.observations["joint_positions"]
    assert q.ranges is not None and len(q.ranges) == 7
    delta = c.actions["delta_ee"]
    lo, hi = delta.ranges[5]
    assert lo < 0 and 40 < hi < 55  # the 0-40 dimension keeps its own bounds
    assert all(hi - lo < 5 for lo, hi in delta.ranges[:5])  # and does not widen the others
    report = validate(folder, contract=path, run=RUN).report
    sat = [f for f in report["findings"] if f["code"] == "V103"]
    assert sat and {f["key"] for f in sat} == {"observations/joint_positions"}
    assert all("dimension 2 " in f["message"] for f in sat)
    assert not [f for f in report["findings"] if f["code"] in ("V102", "V104", "V105") or f["code"][0] == "S"]
    assert "joint_positions: dimension 2 sits at" in path.read_text()


def test_pinned_needs_a_continuous_dimension_held_at_one_extreme_while_the_rest_moves():
    from democli.infer import KeyStats

    t = np.linspace(0, 1, 200)
    ramp = np.sin(6 * t)
    cases = {  # name: (values, pinned (low, high) of dimension 0)
        "clipped joint": (np.stack([np.minimum(ramp, 0.6), t], axis=1), (False, True)),
        "robot at rest": (
            np.stack([np.where(t < 0.3, ramp.min(), ramp), np.where(t < 0.3, 0.0, t)], axis=1),
            (False, False),
        ),  # nothing else moves while it sits at its minimum
        "gripper open and closed": (np.stack([np.clip((ramp + 0.2) / 0.4 * 40, 0, 40), t], axis=1), (False, False)),
        "switch": (np.stack([np.round(ramp * 2), t], axis=1), (False, False)),
        "1-D clipped": (np.maximum(ramp, -0.5)[:, None], (True, False)),
    }
    for name, (values, want) in cases.items():
        ks = KeyStats((values.shape[1],), "float32", False, None)
        ks.add(values)
        assert ks.pinned(0) == want, name


def test_unit_quaternion_slices_are_declared(tmp_path, clean_sample):
    _, c = _draft(tmp_path, clean_sample, sample=5)
    quat = c.observations["ee_pose"].quaternion
    assert (quat.start, quat.stop) == (3, 7)
    assert c.observations["joint_positions"].quaternion is None and c.actions["delta_ee"].quaternion is None


def test_round_out_never_lands_on_a_value():
    for lo, hi in [(0.0, 1.0), (-3.2, 3.2), (0.1234, 0.5678), (-0.001, 0.0)]:
        a, b = round_out(lo, hi)
        assert a < lo and b > hi


def test_infer_on_synthetic_canonical(clean_sample, tmp_path):
    out, c = _draft(tmp_path, clean_sample, sample=10)
    assert c.control_hz == 10
    assert c.observations["joint_positions"].shape == (7,) and c.observations["joint_positions"].dtype == "float32"
    assert c.observations["image_wrist"].is_image
    assert c.actions["gripper"].kind == "binary"
    assert {"task_id", "operator_id", "session_id"} <= set(c.metadata_required)
    report = validate(clean_sample, contract=out, run=RUN).report
    assert _codes(report, "S") == [] and _codes(report, "V") == []


# ------------------------------------------------------------------ 5. nothing to read


def test_metadata_only_is_exit_2_saying_the_data_is_missing(tmp_path):
    folder = _dobot_copy(tmp_path)
    shutil.rmtree(folder / "data")
    with pytest.raises(
        InputError,
        match=r"the metadata lists 10 episodes but their data files are missing "
        r"\(data/chunk-000/episode_000000.parquet",
    ):
        infer_contract(folder)
    proc = _cli("contract", "infer", folder)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and proc.stdout == ""


def test_videos_only_and_zero_episodes_are_exit_2(tmp_path):
    folder = _dobot_copy(tmp_path)
    shutil.rmtree(folder / "data")
    (folder / "meta" / "episodes.jsonl").write_text("")
    (folder / "videos" / "chunk-000" / "observation.images.top").mkdir(parents=True)
    shutil.copy(
        shared_data(DOBOT) / "videos/chunk-000/observation.images.top/episode_000000.mp4",
        folder / "videos/chunk-000/observation.images.top/episode_000000.mp4",
    )
    with pytest.raises(InputError, match=r"meta/ lists no episodes .* only videos are here \(1 under videos/\)"):
        infer_contract(folder)
    shutil.rmtree(folder / "videos")
    edit_info(folder, lambda info: info.update(total_episodes=0, total_frames=0))
    proc = _cli("contract", "infer", folder)
    assert proc.returncode == 2 and "no episodes to infer a contract from" in proc.stderr


def test_a_camera_whose_videos_are_all_absent_is_left_out_with_a_comment(tmp_path):
    folder = _dobot_copy(tmp_path)  # without its videos
    path, c = _draft(tmp_path, folder)
    text = path.read_text()
    assert "images.top" not in c.observations and not c.cameras
    assert "# images.top: left out of this draft: every sampled episode lacks it" in text
    report = validate(folder, contract=path, run=RUN).report
    assert ("F203", "observation.images.top") in _codes(report)
    assert _codes(report, "S") == []


def test_a_present_camera_is_declared(tmp_path):
    _, c = _draft(tmp_path, shared_data(DOBOT))
    # The camera keeps the source's name: every export writes it back as observation.images.top.
    spec = c.observations["images.top"]
    assert spec.shape == (480, 640, 3) and spec.camera == "top" and list(c.cameras) == ["top"]


# ------------------------------------------------------------------ 6. unknown layouts


def _unknown_file(path):
    with h5py.File(path, "w") as f:
        f.create_dataset("traj/joint_pos", data=np.zeros((20, 7), "f4"))
        f.create_dataset("traj/cmd", data=np.zeros((20, 7), "f4"))
        f.create_dataset("observations/images/cam", data=np.zeros((20, 4, 4, 3), "u1"))  # groups only: not canonical
    return path


def test_an_unknown_hdf5_layout_is_named_with_what_it_holds(tmp_path):
    path = _unknown_file(tmp_path / "ep.hdf5")
    for args in (("contract", "infer", path), ("validate", path, "--contract", CONTRACT)):
        proc = _cli(*args)
        assert proc.returncode == 2, proc.stderr
        assert "unknown layout" in proc.stderr and "canonical" not in proc.stderr.split("\n")[0]
        assert (
            "traj/joint_pos [20, 7] float32" in proc.stderr
            and "observations/images/cam [20, 4, 4, 3] uint8" in proc.stderr
        )
        assert "source:" in proc.stderr and "--input-format" in proc.stderr and "Traceback" not in proc.stderr


def test_an_unknown_file_beside_readable_ones_is_one_F101(tmp_path, clean_sample):
    folder = tmp_path / "mixed"
    folder.mkdir()
    shutil.copy(min(clean_sample.glob("*.h5")), folder / "a.h5")
    _unknown_file(folder / "b.hdf5")
    report = validate(folder, contract=CONTRACT, run=RUN).report
    on_b = [f for f in report["findings"] if f["episode"] == "b"]
    assert [f["code"] for f in on_b] == ["F101"] and "unknown layout: observations/" in on_b[0]["message"]


def test_robosuite_files_say_what_they_hold():
    for name, shown in (
        ("lift_panda_v1.hdf5", "data/demo_1/states [412, 32] float64"),
        ("sawyer_lift_v03.hdf5", "data/demo_1/ (and 1 more like it)"),
    ):
        proc = _cli("contract", "infer", shared_data(f"robosuite/{name}"))
        assert proc.returncode == 2 and "not robomimic's layout" in proc.stderr and shown in proc.stderr


# ------------------------------------------------------------------ 7. robomimic keys nested below obs/


def _mimicgen_file(path):
    episodes = [make_episode(3, i)[0] for i in range(2)]
    robomimic_file(path, episodes)
    with h5py.File(path, "r+") as f:
        for i, ep in enumerate(episodes):
            n = len(ep.timestamps)
            g = f[f"data/demo_{i}/obs"]
            pose = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
            pose[:, :3, 3] = ep.observations["ee_pose"][:, :3]
            g.create_dataset("datagen_info/eef_pose", data=pose)
            g.create_dataset("datagen_info/subtask_term_signals/grasp", data=(np.arange(n) > n // 2).astype("f8"))
    return path


def test_robomimic_nested_obs_keys_are_found_and_reachable(tmp_path):
    path = _mimicgen_file(tmp_path / "mimicgen.hdf5")
    draft, c = _draft(tmp_path, path)
    assert c.observations["datagen_info.eef_pose"].source == "obs/datagen_info/eef_pose"
    assert c.observations["datagen_info.eef_pose"].shape == (4, 4)
    assert c.observations["datagen_info.subtask_term_signals.grasp"].kind == "binary"
    assert _codes(validate(path, contract=draft, run=RUN).report, "S") == []
    text = CONTRACT.read_text().replace(
        "joint_positions: {shape: [7], dtype: float32,",
        "eef_pose: {shape: [4, 4], dtype: float32, source: obs/datagen_info/eef_pose}"
        "\n  joint_positions: {shape: [7], dtype: float32,",
    )
    hand = tmp_path / "hand.yaml"
    hand.write_text(text)
    report = validate(path, contract=hand, run=RUN).report
    assert ("S101", "observations/eef_pose") not in _codes(report)
    assert {f["code"] for f in report["findings"] if f["key"] == "observations/eef_pose"} == {"V201"}  # eye rows


# ------------------------------------------------------------------ CONFIRM lines: the draft is valid as written


def test_every_confirm_line_is_a_comment_and_the_draft_loads_unedited(tmp_path):
    for path in (shared_data(DOBOT), shared_data("lerobot/unitree_g1_inspire_v21")):
        text = infer_contract(path).text
        confirms = [line for line in text.splitlines() if "CONFIRM" in line]
        assert confirms and all("#" in line and line.index("#") < line.index("CONFIRM") for line in confirms)
        parse_contract(text)
    with pytest.raises(ContractError, match="starts with a letter"):
        parse_contract(
            "contract: 00-sample\nversion: 0.1.0\ncontrol_hz: 10\nobservations: {q: {shape: [1], "
            "dtype: float32}}\nactions: {a: {shape: [1], dtype: float32}}\n"
        )
