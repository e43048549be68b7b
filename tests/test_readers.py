"""Readers of foreign layouts: real samples with known defects, and synthetic round trips."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from conftest import CONTRACT, ROOT, shared_data
from reader_samples import aloha_file, rlds_folder, robomimic_file
from democli.contract import load_contract, parse_contract
from democli.formats import open_input
from democli.formats.protobuf import parse_example
from democli.formats.tfrecord import iter_payloads
from democli.infer import infer_contract
from democli.pipeline import RunOptions
from democli.pipeline.validate import validate
from democli.synth import make_episode

RUN = RunOptions(workers=1, cache_dir=None)


def _validate_with_inferred(tmp_path, path, **kw):
    contract = tmp_path / "contract.yaml"
    contract.write_text(infer_contract(path).text)
    return validate(path, contract=contract, run=kw.pop("run", RUN), **kw)


def _codes(report):
    return sorted((f["code"], f["key"]) for f in report["findings"])


# ------------------------------------------------------------------ LeRobot


def test_lerobot_v30_reports_exactly_the_known_defects(tmp_path):
    path = shared_data("lerobot/reachy2_apple_storage_v30")
    result = _validate_with_inferred(tmp_path, path)
    r = result.report
    assert result.input_format == "lerobot"
    assert r["episodes"]["checked"] == 3
    # Action dimension 7 really is one value in all 899 rows (checked below, independently).
    assert _codes(r) == [
        ("F201", "meta/info.json"),
        ("F202", "splits.train"),
        ("F203", "observation.image"),
        ("V201", "actions/action"),
    ]
    msgs = {f["code"]: f["message"] for f in r["findings"]}
    assert "total_frames 14983" in msgs["F201"] and "899" in msgs["F201"]
    assert "0:50" in msgs["F202"]
    import pyarrow.parquet as pq

    action = np.stack(pq.read_table(path / "data/chunk-000/file-000.parquet").column("action").to_pylist())
    assert action.shape == (899, 19) and np.ptp(action[:, 7]) == 0


def test_lerobot_v21_sample(tmp_path):
    path = shared_data("lerobot/unitree_g1_inspire_v21")
    inp = open_input(path)
    assert len(inp.refs) == 100 and inp.refs[42].id == "episode_000042"
    result = _validate_with_inferred(tmp_path, path, run=RunOptions(workers=2, cache_dir=None))
    r = result.report
    assert r["episodes"]["checked"] == 100 and r["episodes"]["with_errors"] == 0
    assert sorted(set(_codes(r))) == [
        ("F203", "observation.images.cam_high"),
        ("V103", "actions/action"),
        ("V103", "observations/state"),
    ]
    # the right hand's thumb sits at its limit for a third of the frames: the draft keeps that bound
    # (saturation stays visible) and nothing else is at a bound
    assert {f["message"].split("(")[1].split(")")[0] for f in r["findings"] if f["code"] == "V103"} <= {
        "kRightHandThumbBend",
        "kRightHandThumbRotation",
        "kRightHandIndex",
    }
    assert "100 of 100" in next(f for f in r["findings"] if f["code"] == "F203")["message"]
    contract = parse_contract(infer_contract(path).text)
    assert contract.observations["state"].names[0] == "kLeftShoulderPitch"  # nested names flattened
    assert len(contract.observations["state"].names) == 26


def test_lerobot_version_links_sources_once_and_reopens(tmp_path):
    path = shared_data("lerobot/reachy2_apple_storage_v30")
    contract = tmp_path / "c.yaml"
    contract.write_text(infer_contract(path).text)
    out = tmp_path / "v1"
    validate(path, out=out, contract=contract, run=RUN)
    manifest = json.loads((out / "dataset.json").read_text())
    sources = {e["source"]["path"] for e in manifest["episodes"]}
    assert sources == {"sources/data/chunk-000/file-000.parquet"}
    assert [e["source"]["locator"] for e in manifest["episodes"]] == ["0", "1", "2"]
    assert [e["frames"] for e in manifest["episodes"]] == [299, 300, 300]
    assert (out / "sources/meta/info.json").is_file()
    assert (out / "sources/data/chunk-000/file-000.parquet").stat().st_nlink >= 2  # linked, not copied
    again = validate(out, run=RUN).report
    assert _codes(again) == _codes(validate(path, contract=contract, run=RUN).report)
    out2 = tmp_path / "v2"
    validate(out, out=out2, run=RUN)
    hashes = [e["hash"] for e in json.loads((out2 / "dataset.json").read_text())["episodes"]]
    assert hashes == [e["hash"] for e in manifest["episodes"]] and len(set(hashes)) == 3


def test_source_mapping_slices_a_lerobot_vector(tmp_path):
    path = shared_data("lerobot/reachy2_apple_storage_v30")
    text = infer_contract(path).text.replace(
        "  state: {shape: [19]",
        '  arm: {shape: [7], dtype: "float32", source: "observation.state[0:7]"}\n'
        '  rest: {shape: [12], dtype: "float32", source: "observation.state[7:19]"}\n'
        "  unused: {shape: [19]",
    )
    text = text.replace('source: "observation.state"}', 'source: "nothing.here"}')
    contract = tmp_path / "c.yaml"
    contract.write_text(text)
    c = load_contract(contract)
    inp = open_input(path)
    with inp.open(inp.refs[0], c) as ep:
        arm = ep.read("observations/arm")
        assert ep.arrays["observations/arm"].shape == (299, 7)
        assert "observations/state" not in ep.arrays  # consumed by the mapping
    with inp.open(inp.refs[0]) as raw:
        np.testing.assert_array_equal(arm, raw.read("observations/state")[:, :7])
    r = validate(path, contract=contract, run=RUN).report
    assert ("S101", "observations/unused") in _codes(r)
    assert not any(f["code"] == "S104" for f in r["findings"])


# ------------------------------------------------------------------ RLDS


def test_rlds_bridge_sample(tmp_path):
    path = shared_data("rlds/bridge_debug")
    inp = open_input(path)
    assert [r.id for r in inp.refs[:2]] == ["train_000000", "train_000001"]
    assert len(inp.refs) == 50 and sum(r.id.startswith("val_") for r in inp.refs) == 25
    shard = inp.root / inp.refs[0].path
    truth = [parse_example(p) for p in iter_payloads(shard)]
    for ref, record in zip(inp.refs[:25], truth):
        with inp.open(ref) as ep:
            assert ep.arrays["observations/image_0"].shape == (10, 64, 64, 3)
            img = ep.read("observations/image_0")
            assert img.dtype == np.uint8 and img.shape == (10, 64, 64, 3) and img.std() > 0
            np.testing.assert_array_equal(ep.read("observations/state").ravel(), record["steps/observation/state"])
            np.testing.assert_array_equal(ep.read("actions/action"), record["steps/action"].reshape(10, 7))
    r = _validate_with_inferred(tmp_path, path, run=RunOptions(workers=2, cache_dir=None)).report
    assert r["episodes"]["checked"] == 50
    assert _codes(r) == [("F210", "timestamps"), ("V202", "observations/image_3")]


def test_rlds_round_trip_and_worker_counts(tmp_path):
    folder, truth = rlds_folder(tmp_path, {"train": 4, "val": 2})
    inp = open_input(tmp_path / "rlds")
    assert [r.id for r in inp.refs] == sorted(truth)
    for ref in inp.refs:
        with inp.open(ref) as ep:
            t = truth[ref.id]
            np.testing.assert_array_equal(ep.read("observations/state"), t["state"])
            np.testing.assert_array_equal(ep.read("actions/action"), t["action"])
            assert ep.read("observations/image").shape == (6, 8, 8, 3)
            index = sorted(truth).index(ref.id)
            order = [*(f"train_{i:06d}" for i in range(4)), *(f"val_{i:06d}" for i in range(2))]
            assert json.loads(ep.metadata_raw) == {
                "file_path": f"ep{order.index(ref.id)}.npy",
                "language_instruction": "pick the cup",
            }, index
    outs = []
    for workers in (1, 2):
        out = tmp_path / f"v{workers}"
        validate(folder, out=out, contract=CONTRACT, run=RunOptions(workers=workers, cache_dir=None))
        outs.append((out / "dataset.json").read_bytes())
        assert (out / "reports/validate.json").is_file()
    assert outs[0] == outs[1]


def test_rlds_identical_records_hash_alike(tmp_path):
    from reader_samples import rlds_episode
    from democli.formats.tfrecord import write_records

    folder, _ = rlds_folder(tmp_path, {"train": 2})
    payload, _ = rlds_episode(0)
    write_records(folder / "toy-train.tfrecord-00000-of-00001", [payload, payload])
    out = tmp_path / "v"
    validate(folder, out=out, contract=CONTRACT, run=RUN)
    eps = json.loads((out / "dataset.json").read_text())["episodes"]
    assert eps[0]["hash"] == eps[1]["hash"] and eps[0]["hash"].startswith("xxh3_128:")
    assert [e["source"]["locator"] for e in eps] == ["train:0:0", "train:0:1"]


# ------------------------------------------------------------------ HDF5 layouts


def test_robosuite_raw_is_refused_clearly():
    for name in ("lift_panda_v1.hdf5", "sawyer_lift_v03.hdf5"):
        path = shared_data(f"robosuite/{name}")
        proc = subprocess.run(
            [sys.executable, "-m", "democli", "validate", str(path), "--contract", str(CONTRACT)],
            capture_output=True,
            text=True,
            env={"PYTHONPATH": str(ROOT / "src"), "PATH": ""},
        )
        assert proc.returncode == 2, proc.stderr
        assert "robosuite" in proc.stderr and "not robomimic" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("first", [0, 1])
def test_robomimic_round_trip(tmp_path, first):
    episodes = [make_episode(3, i)[0] for i in range(3)]
    path = robomimic_file(tmp_path / "demos.hdf5", episodes, first=first, masks={"valid": [f"demo_{first}"]})
    inp = open_input(path)
    assert inp.format == "robomimic"
    assert [r.id for r in inp.refs] == sorted(f"demo_{first + i}" for i in range(3))
    for i, ep_truth in enumerate(episodes):
        ref = next(r for r in inp.refs if r.locator == f"demo_{first + i}")
        with inp.open(ref) as ep:
            for key, value in ep_truth.observations.items():
                np.testing.assert_array_equal(ep.read(f"observations/{key}"), value)
            actions = np.concatenate(
                [ep_truth.actions[k].reshape(len(ep_truth.timestamps), -1) for k in sorted(ep_truth.actions)], axis=1
            )
            np.testing.assert_array_equal(ep.read("actions/action"), actions)
            meta = json.loads(ep.metadata_raw)
            assert meta["env_args"]["env_name"] == "Lift"
            assert meta["filter_keys"] == (["valid"] if i == 0 else [])


def test_robomimic_validates_with_sources_and_derived_clock(tmp_path):
    episodes = [make_episode(3, i)[0] for i in range(3)]
    folder = tmp_path / "in"
    folder.mkdir()
    robomimic_file(folder / "a.hdf5", episodes)
    robomimic_file(folder / "b.hdf5", episodes)  # the same content in another file
    text = CONTRACT.read_text()
    text = text.replace(
        "delta_ee: {shape: [6], dtype: float32,", 'delta_ee: {shape: [6], dtype: float32, source: "actions[1:7]",'
    ).replace(
        "gripper:  {shape: [1], dtype: float32,", 'gripper:  {shape: [1], dtype: float32, source: "actions[0:1]",'
    )
    contract = tmp_path / "c.yaml"
    contract.write_text(text)
    out = tmp_path / "v"
    r = validate(folder, out=out, contract=contract, run=RUN).report
    codes = {f["code"] for f in r["findings"]}
    assert "F210" in codes and not codes & {"S101", "S102", "S103", "S104", "T101", "T103", "T108"}
    eps = json.loads((out / "dataset.json").read_text())["episodes"]
    assert [e["id"] for e in eps][:2] == ["a__demo_0", "a__demo_1"]
    assert {e["source"]["path"] for e in eps} == {"sources/a.hdf5", "sources/b.hdf5"}
    by_id = {e["id"]: e["hash"] for e in eps}
    assert by_id["a__demo_1"] == by_id["b__demo_1"] != by_id["a__demo_0"]


@pytest.mark.parametrize("compressed", [False, True])
def test_aloha_round_trip(tmp_path, compressed):
    ep_truth, _ = make_episode(3, 0)
    path = aloha_file(tmp_path / "episode_0.hdf5", ep_truth, compressed=compressed)
    inp = open_input(path)
    assert inp.format == "aloha" and inp.refs[0].id == "episode_0"
    with inp.open(inp.refs[0]) as ep:
        np.testing.assert_array_equal(ep.read("observations/qpos"), ep_truth.observations["joint_positions"])
        assert json.loads(ep.metadata_raw) == {"sim": True}
        image = ep.read("observations/image_wrist")
        want = ep_truth.observations["image_wrist"]
        assert image.shape == want.shape and image.dtype == np.uint8
        if compressed:
            assert np.abs(image.astype(int) - want).mean() < 12  # JPEG is lossy
        else:
            np.testing.assert_array_equal(image, want)
        assert ep.read_slice("observations/image_wrist", 2, 4).shape == (2,) + want.shape[1:]


def test_grouped_file_and_seed_variant(tmp_path):
    from democli.formats.writer import write_episode

    episodes = [make_episode(3, i)[0] for i in range(2)]
    path = tmp_path / "many.h5"
    with h5py.File(path, "w") as f:
        for i, ep in enumerate(episodes):
            g = f.create_group(f"episode_{i:06d}")
            for k, v in ep.observations.items():
                g.create_dataset(f"obs/{k}", data=v)
            g.create_dataset("obs/depth", data=np.zeros((len(ep.timestamps), 4, 5), dtype=np.uint16))
            g.create_dataset("actions", data=ep.actions["delta_ee"])
            g.create_dataset("metadata", data=json.dumps({"task_id": "t", "success": True}))
    inp = open_input(path)
    assert inp.format == "grouped" and [r.id for r in inp.refs] == ["episode_000000", "episode_000001"]
    with inp.open(inp.refs[1]) as ep:
        np.testing.assert_array_equal(ep.read("observations/ee_pose"), episodes[1].observations["ee_pose"])
        np.testing.assert_array_equal(ep.read("actions/action"), episodes[1].actions["delta_ee"])
        assert ep.arrays["observations/depth"].shape == (len(episodes[1].timestamps), 4, 5)
        assert json.loads(ep.metadata_raw)["task_id"] == "t"

    variant = tmp_path / "variant"
    variant.mkdir()
    ep = episodes[0]
    write_episode(
        variant / "ep.h5",
        timestamps=ep.timestamps,
        observations=ep.observations,
        actions=ep.actions["delta_ee"],
        metadata=None,
    )
    with h5py.File(variant / "ep.h5", "r+") as f:
        f.attrs["task_id"] = "pick"
        f.attrs["success"] = True
    inp = open_input(variant)
    with inp.open(inp.refs[0]) as e:
        np.testing.assert_array_equal(e.read("actions/action"), ep.actions["delta_ee"])
        assert json.loads(e.metadata_raw) == {"success": True, "task_id": "pick"}


def test_lerobot_videos_decode_under_deep(tmp_path):
    from reader_samples import lerobot_clean, write_video

    folder = lerobot_clean(tmp_path)
    run = RunOptions(workers=1, cache_dir=None)
    report = validate(folder, contract=CONTRACT, select=("F1",), deep=True, run=run).report
    assert report["findings"] == []
    # A video cut short: its container index shows which rows of the last episode have no
    # frame (C103); the frames it holds decode (no C101), and F105 leaves videos to C101.
    write_video(folder / "videos" / "observation.image" / "chunk-000" / "file-000.mp4", frames=700, fps=30)
    report = validate(folder, contract=CONTRACT, select=("F105", "C1"), deep=True, run=run).report
    assert [(f["code"], f["episode"], f["frames"]) for f in report["findings"]] == [
        ("C103", "episode_000002", [101, 299])
    ]


# ------------------------------------------------------------------ LeRobot: damaged inputs
# Each case damages a copy of the real v3.0 sample (known findings: F201, F202, F203, V201) and
# checks the exact finding or error democli gives instead of a traceback.

REACHY_KNOWN = [
    ("F201", "meta/info.json"),
    ("F202", "splits.train"),
    ("F203", "observation.image"),
    ("V201", "actions/action"),
]
REACHY_DATA = "data/chunk-000/file-000.parquet"


@pytest.fixture
def reachy(tmp_path):
    import shutil

    folder = tmp_path / "reachy"
    shutil.copytree(shared_data("lerobot/reachy2_apple_storage_v30"), folder)
    for p in folder.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    contract = tmp_path / "contract.yaml"
    contract.write_text(infer_contract(folder).text)  # from the undamaged copy
    return folder, contract


def _edit_info(folder, edit):
    path = folder / "meta" / "info.json"
    info = json.loads(path.read_text())
    edit(info)
    path.write_text(json.dumps(info))


def _rewrite_data(folder, edit):
    import pyarrow.parquet as pq

    path = folder / REACHY_DATA
    pq.write_table(edit(pq.read_table(path)), path)


def test_lerobot_without_codebase_version_is_read_by_its_layout(reachy):
    folder, contract = reachy
    _edit_info(folder, lambda info: info.pop("codebase_version"))
    r = validate(folder, contract=contract, run=RUN).report
    assert r["episodes"]["checked"] == 3 and _codes(r) == REACHY_KNOWN


@pytest.mark.parametrize(
    "where, value, said",
    [
        (("features",), 1, "features is 1, not an object"),
        (("features", "action"), [19], "features.action is [19], not an object"),
        (("features", "action", "shape"), "19", "features.action.shape is '19', not a list of sizes"),
        (("features", "observation.image", "info"), 3, "features.observation.image.info is 3, not an object"),
        (("data_path",), 7, "data_path is 7, not a path template"),
        (("data_path",), "data/{chunk}.parquet", "data_path 'data/{chunk}.parquet': field {chunk} is not one of"),
        (("data_path",), "../../{chunk_index}.parquet", "leads outside the dataset folder"),
        (("chunks_size",), 0, "chunks_size is 0, not a positive count"),
        (("fps",), "thirty", "fps is 'thirty', not a number"),
    ],
)
def test_lerobot_info_json_of_the_wrong_type_is_an_input_error(reachy, where, value, said):
    from democli.errors import InputError

    folder, _ = reachy

    def edit(info):
        holder = info
        for key in where[:-1]:
            holder = holder[key]
        holder[where[-1]] = value

    _edit_info(folder, edit)
    with pytest.raises(InputError) as err:
        open_input(folder)
    assert "info.json" in str(err.value) and said in str(err.value)


def test_lerobot_declared_totals_and_splits_of_the_wrong_type_are_findings(reachy):
    folder, contract = reachy
    _edit_info(folder, lambda info: info.update(total_frames="many", splits=["0:3"]))
    r = validate(folder, contract=contract, run=RUN).report
    msgs = [f["message"] for f in r["findings"] if f["code"] in ("F201", "F202")]
    assert "info.json declares total_frames 'many', not a count; the data holds 899 frames" in msgs
    assert 'splits is [\'0:3\'], not an object like {"train": "0:50"}' in msgs


def test_lerobot_a_huge_split_range_is_counted_not_walked(reachy):
    folder, contract = reachy
    _edit_info(folder, lambda info: info.update(splits={"train": f"0:{10**15}"}))
    r = validate(folder, contract=contract, run=RUN).report
    f202 = [f["message"] for f in r["findings"] if f["code"] == "F202"]
    assert f202 == [
        f"split train is declared as 0:{10**15} but {10**15 - 3} of its {10**15} episodes are not "
        f"in the dataset (3 episodes present)"
    ]


def test_lerobot_data_path_to_a_missing_file_is_one_F203(reachy):
    folder, contract = reachy
    _edit_info(folder, lambda info: info.update(data_path="data/moved-{chunk_index}-{file_index}.parquet"))
    r = validate(folder, contract=contract, run=RUN).report
    assert r["episodes"]["checked"] == 0
    f203 = [f for f in r["findings"] if f["code"] == "F203" and f["key"] == "data/moved-0-0.parquet"]
    assert len(f203) == 1 and "of 3 episodes (episode_000000, episode_000001, episode_000002)" in f203[0]["message"]
    assert not any(f["code"] == "F101" for f in r["findings"])


def test_lerobot_truncated_data_file_is_F101_per_episode(reachy):
    folder, contract = reachy
    path = folder / REACHY_DATA
    path.write_bytes(path.read_bytes()[:100])
    r = validate(folder, contract=contract, run=RUN).report
    f101 = [f for f in r["findings"] if f["code"] == "F101"]
    assert [f["episode"] for f in f101] == ["episode_000000", "episode_000001", "episode_000002"]
    assert all(f["message"].startswith(f"cannot open {REACHY_DATA} ") for f in f101)
    assert "info.json declares total_frames 14983, the data holds 0 frames" in [
        f["message"] for f in r["findings"] if f["code"] == "F201"
    ]


def test_lerobot_unreadable_data_file_without_episode_metadata_is_one_F101(reachy):
    import shutil

    folder, contract = reachy
    shutil.rmtree(folder / "meta" / "episodes")  # episodes are then listed from the data files
    (folder / REACHY_DATA).write_bytes(b"")
    r = validate(folder, contract=contract, run=RUN).report
    f101 = [f for f in r["findings"] if f["code"] == "F101"]
    assert len(f101) == 1 and f101[0]["key"] == REACHY_DATA and f101[0]["episode"] is None
    assert str(folder) not in f101[0]["message"]  # no machine path in a report


def test_lerobot_declared_column_missing_from_the_data_is_F204(reachy):
    folder, contract = reachy
    _rewrite_data(folder, lambda t: t.remove_column(t.column_names.index("observation.state")))
    r = validate(folder, contract=contract, run=RUN).report
    assert [f["message"] for f in r["findings"] if f["code"] == "F204"] == [
        f"observation.state is declared in info.json but {REACHY_DATA} has no such column"
    ]
    assert ("S101", "observations/state") in _codes(r)


def test_lerobot_string_column_declared_float_is_F204_and_not_presented(reachy):
    import pyarrow as pa

    folder, contract = reachy
    _rewrite_data(
        folder,
        lambda t: t.set_column(
            t.column_names.index("observation.state"), "observation.state", pa.array(["[0.1, 0.2]"] * len(t))
        ),
    )
    r = validate(folder, contract=contract, run=RUN).report
    assert [f["message"] for f in r["findings"] if f["code"] == "F204"] == [
        f"observation.state in {REACHY_DATA} holds string, info.json declares float32"
    ]
    inp = open_input(folder)
    with inp.open(inp.refs[0]) as ep:
        assert "observations/state" not in ep.arrays and ep.blocked["observations/state"].reason == "type"


def test_lerobot_ragged_vectors_are_F204(reachy):
    import pyarrow as pa

    folder, contract = reachy

    def ragged(t):
        i = t.column_names.index("action")
        rows = t.column(i).to_pylist()
        rows[5] = rows[5][:-2]
        return t.set_column(i, "action", pa.array(rows, pa.list_(pa.float32())))

    _rewrite_data(folder, ragged)
    r = validate(folder, contract=contract, run=RUN).report
    assert [f["message"] for f in r["findings"] if f["code"] == "F204"] == [
        f"action in {REACHY_DATA} holds lists of different lengths (17-19)"
    ]


def test_lerobot_one_episodes_null_rows_leave_the_others_as_they_read(reachy):
    """Columns convert to numpy once per decoded table, except where some episode's rows could not
    be presented (here null rows of observation.state in episode_000001 only): that episode's key
    is blocked as before, and the other two read the same values and dtype as from the intact file."""
    import pyarrow as pa

    folder, contract = reachy
    inp = open_input(folder)
    intact = {}
    for ref in inp.refs:
        with inp.open(ref) as ep:
            intact[ref.id] = (ep.read("observations/state"), ep.read("timestamps"), ep.read("actions/action"))

    def nulls(t):
        i = t.column_names.index("observation.state")
        rows = t.column(i).to_pylist()
        episode = t.column("episode_index").to_pylist()
        rows = [None if e == 1 and k % 7 == 0 else r for k, (r, e) in enumerate(zip(rows, episode))]
        return t.set_column(i, "observation.state", pa.array(rows, t.schema.field(i).type))

    _rewrite_data(folder, nulls)
    inp = open_input(folder)
    for ref in inp.refs:
        with inp.open(ref) as ep:
            if ref.id == "episode_000001":
                assert "observations/state" not in ep.arrays
                assert ep.blocked["observations/state"].message == "column observation.state has empty (null) rows"
                continue
            for got, want in zip(
                (ep.read("observations/state"), ep.read("timestamps"), ep.read("actions/action")), intact[ref.id]
            ):
                np.testing.assert_array_equal(got, want)
                assert got.dtype == want.dtype and got.shape == want.shape
            np.testing.assert_array_equal(ep.read_slice("observations/state", 5, 9), intact[ref.id][0][5:9])
    r = validate(folder, contract=contract, run=RUN).report
    assert _codes(r) == sorted(REACHY_KNOWN + [("F204", "observation.state")])
    assert [f["message"] for f in r["findings"] if f["code"] == "F204"] == [
        f"observation.state in {REACHY_DATA} has empty (null) rows"
    ]


@pytest.mark.parametrize("window", [0, None])
@pytest.mark.parametrize("statistics", [True, False])
def test_lerobot_episode_reads_only_the_row_groups_that_hold_it(reachy, statistics, window, monkeypatch):
    """Row groups of 100 rows cut across episodes (299, 300, 300 frames): an episode must read as
    from the one-row-group file, decoding only its groups (and, with a window, the groups after
    them up to WINDOW_ROWS rows) when the file has episode_index statistics and the whole file
    when it has none; its share of the file's bytes is the same either way."""
    import pyarrow.parquet as pq

    from democli.formats import lerobot
    from democli.formats.lerobot import parquet

    if window is not None:
        monkeypatch.setattr(parquet, "WINDOW_ROWS", window)
    folder, contract = reachy
    path = folder / REACHY_DATA
    inp = open_input(folder)
    whole = {}
    for ref in inp.refs:
        with inp.open(ref) as ep:
            whole[ref.id] = {p: ep.read(p) for p in ep.arrays if ep.arrays[p].compression is None}
    table = pq.read_table(path)
    pq.write_table(table, path, row_group_size=100, write_statistics=statistics)
    assert pq.ParquetFile(path).metadata.num_row_groups == 9
    own = {"episode_000000": 300, "episode_000001": 400, "episode_000002": 399}  # rows of its groups
    inp = open_input(folder)
    stored = {}
    for ref in inp.refs:
        with inp.open(ref) as ep:
            held = next(iter(lerobot._TABLES.values()))[0].num_rows
            if not statistics:
                assert held == 899
            elif window == 0:
                assert held == own[ref.id]
            else:  # the first episode's decode holds the file's 899 rows; the others read from it
                assert held == 899
            stored[ref.id] = ep.stored_bytes
            assert sorted(whole[ref.id]) == sorted(p for p in ep.arrays if ep.arrays[p].compression is None)
            for p, arr in whole[ref.id].items():
                np.testing.assert_array_equal(ep.read(p), arr)
                assert ep.read(p).dtype == arr.dtype
    if statistics:
        # only some groups decoded: an episode's share is its rows' (299, 300, 300), window or not
        size = path.stat().st_size
        assert stored == {k: size * v // 899 for k, v in zip(sorted(own), (299, 300, 300))}
    assert _codes(validate(folder, contract=contract, run=RUN).report) == REACHY_KNOWN


# -- Diffusion Policy replay buffers (zarr v2, read with numpy alone) ------------------------------


def _zarr_array(path, data, chunks, *, order="C", sep=".", compressor=None):
    """A zarr v2 array written by hand the way zarr 2.x lays it out (edge chunks padded)."""
    import itertools

    path.mkdir(parents=True)
    meta = {
        "zarr_format": 2,
        "shape": list(data.shape),
        "chunks": list(chunks),
        "dtype": data.dtype.str,
        "compressor": compressor,
        "fill_value": 0,
        "filters": None,
        "order": order,
        "dimension_separator": sep,
    }
    (path / ".zarray").write_text(json.dumps(meta))
    grid = [range(-(-s // c)) for s, c in zip(data.shape, chunks)]
    for index in itertools.product(*grid):
        block = np.zeros(chunks, dtype=data.dtype)
        part = data[tuple(slice(i * c, (i + 1) * c) for i, c in zip(index, chunks))]
        block[tuple(slice(0, n) for n in part.shape)] = part
        name = sep.join(map(str, index))
        (path / name).parent.mkdir(parents=True, exist_ok=True)
        (path / name).write_bytes(block.tobytes(order=order))


def _replay_buffer(root, lengths=(7, 5, 9)):
    """diffusion_policy's common layout (pusht-like): data/img, data/state, data/action and
    meta/episode_ends, no clock; the image chunked across rows and width, the state in F order."""
    rng = np.random.default_rng(3)
    n = sum(lengths)
    truth = {
        "img": rng.integers(0, 255, (n, 6, 8, 3), dtype=np.uint8),
        "state": rng.normal(size=(n, 5)).astype(np.float32),
        "action": rng.normal(size=(n, 2)).astype(np.float32),
        "keypoint": rng.normal(size=(n, 9, 2)).astype(np.float32),
    }
    root.mkdir()
    (root / ".zgroup").write_text('{"zarr_format": 2}')
    for group in ("data", "meta"):
        (root / group).mkdir()
        (root / group / ".zgroup").write_text('{"zarr_format": 2}')
    _zarr_array(root / "data" / "img", truth["img"], (4, 6, 5, 3), sep="/")
    _zarr_array(root / "data" / "state", truth["state"], (6, 5), order="F")
    _zarr_array(root / "data" / "action", truth["action"], (100, 2))
    _zarr_array(root / "data" / "keypoint", truth["keypoint"], (8, 9, 2), compressor={"id": "blosc", "cname": "lz4"})
    _zarr_array(root / "meta" / "episode_ends", np.cumsum(lengths).astype(np.int64), (len(lengths),))
    return truth, lengths


def test_a_replay_buffer_is_detected_and_read_value_for_value(tmp_path):
    store = tmp_path / "pusht_cchi_v7_replay.zarr"
    truth, lengths = _replay_buffer(store)
    for path in (store, tmp_path):  # the store itself, or the folder holding it
        inp = open_input(path)
        assert inp.format == "diffusion-policy" and [r.id for r in inp.refs] == [f"episode_{i:06d}" for i in range(3)]
    inp = open_input(store)
    starts = np.concatenate([[0], np.cumsum(lengths)])
    for i, ref in enumerate(inp.refs):
        with inp.open(ref) as ep:
            lo, hi = starts[i], starts[i + 1]
            assert np.array_equal(ep.read("observations/img"), truth["img"][lo:hi])
            assert np.array_equal(ep.read("observations/state"), truth["state"][lo:hi])
            assert np.array_equal(ep.read("actions/action"), truth["action"][lo:hi])
            assert np.array_equal(ep.read_slice("observations/img", 2, 4), truth["img"][lo + 2 : lo + 4])
            # a compressed array is blocked with its codec named, never read as garbage
            assert "observations/keypoint" not in ep.arrays and "blosc" in ep.blocked["observations/keypoint"].message
            assert ep.derived_clock and "timestamps" not in ep.arrays


def test_a_replay_buffer_goes_through_infer_and_validate(tmp_path):
    store = tmp_path / "buffer.zarr"
    _replay_buffer(store)
    text = infer_contract(store).text
    assert "img: {shape: [6, 8, 3]" in text and "action: {shape: [2]" in text and "keypoint" not in text
    report = _validate_with_inferred(tmp_path, store).report
    assert report["episodes"]["checked"] == 3
    codes = {f["code"] for f in report["findings"]}
    assert not {c for c in codes if c.startswith("S")} and "F210" in codes  # no clock stored: said once


def test_a_damaged_replay_buffer_is_a_message_not_a_traceback(tmp_path):
    store = tmp_path / "buffer.zarr"
    _replay_buffer(store)
    (store / "meta" / "episode_ends" / ".zarray").write_text("{not json")
    proc = subprocess.run(
        [sys.executable, "-m", "democli", "validate", str(store), "--contract", str(CONTRACT)],
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(ROOT / "src"), "PATH": ""},
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "meta/episode_ends/.zarray: cannot read it" in proc.stderr


def test_a_replay_buffer_never_reads_outside_it_nor_a_huge_declared_chunk(tmp_path):
    store = tmp_path / "in" / "buffer.zarr"
    (tmp_path / "in").mkdir()
    _replay_buffer(store)
    secret = tmp_path / "secret.bin"
    secret.write_bytes(np.zeros((6, 5), dtype=np.float32).tobytes())
    chunk = store / "data" / "state" / "0.0"
    chunk.unlink()
    chunk.symlink_to(secret)  # a chunk that leads out of IN
    meta = json.loads((store / "data" / "action" / ".zarray").read_text())
    meta["chunks"] = [1 << 40, 2]  # a chunk nobody could hold: refused from its metadata alone
    (store / "data" / "action" / ".zarray").write_text(json.dumps(meta))
    inp = open_input(store)
    with inp.open(inp.refs[0]) as ep:
        assert "MiB" in ep.blocked["actions/action"].message and "actions/action" not in ep.arrays
        with pytest.raises(Exception) as err:
            ep.read("observations/state")
        assert "link" in str(err.value)  # refused, not followed
    assert f"{inp.refs[0].path}" == ".zgroup" and all(not p.startswith("..") for p in inp.support)


def test_canonical_open_of_the_actions_alone_reads_what_a_full_open_reads(tmp_path):
    """dedup opens a canonical episode for its actions only (nothing else is described, no
    metadata read); every array it presents reads byte for byte as h5py reads it, whatever its
    dtype or byte order, through a soft link too, and a slice past the end is clipped as h5py does."""
    from democli.formats.canonical import CanonicalEpisode
    from democli.formats.episode import EpisodeRef
    from democli.formats.writer import write_episode

    ep, _ = make_episode(4, 0)
    path = tmp_path / "ep.h5"
    write_episode(
        path, timestamps=ep.timestamps, observations=ep.observations, actions=ep.actions, metadata=ep.metadata
    )
    n = len(ep.timestamps)
    with h5py.File(path, "r+") as f:
        f.create_dataset("actions/big_endian", data=np.arange(n * 2, dtype=">f8").reshape(n, 2))
        f.create_dataset("actions/counts", data=np.arange(n, dtype=np.int16), chunks=(7,), compression="gzip")
        f.create_dataset("actions/label", data=np.array([b"x"] * n))
        f["actions/alias"] = h5py.SoftLink("/observations/ee_pose")
        f["observations/elsewhere"] = h5py.ExternalLink("other.h5", "/x")
    ref = EpisodeRef("ep", "ep.h5")
    with CanonicalEpisode(ref, path) as full, CanonicalEpisode(ref, path, ("actions",)) as part:
        actions = {p for p in full.arrays if p.startswith("actions/")}
        assert set(part.arrays) == actions | {"observations/ee_pose"}  # the soft link's target
        assert all(part.arrays[p] == full.arrays[p] for p in part.arrays)
        assert part.metadata_raw is None and json.loads(full.metadata_raw) == ep.metadata
        assert set(part.blocked) == set(full.blocked) == {"observations/elsewhere"}
        with h5py.File(path, "r") as f:
            for p in sorted(actions):
                for got, want in (
                    (part.read(p), f[p][()]),
                    (full.read(p), f[p][()]),
                    (part.read_slice(p, 3, 9), f[p][3:9]),
                    (part.read_slice(p, n - 2, n + 50), f[p][n - 2 : n + 50]),
                    (part.read_slice(p, 5, 5), f[p][5:5]),
                ):
                    assert got.dtype == want.dtype and got.shape == want.shape and got.tobytes() == want.tobytes(), p
