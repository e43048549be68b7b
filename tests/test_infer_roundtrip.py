"""The round trip a fresh user makes first: ``contract infer IN > draft.yaml`` then ``validate IN
--contract draft.yaml``, with the draft unedited. On every real sample and every layout democli can
write, validate exits 0 or 1 with no schema (S) finding; or infer exits 2 with a message saying
why nothing can be read (the robosuite files: their observations exist only after a replay in the
simulator, docs/readers.md).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import ROOT, shared_data
from reader_samples import aloha_file, lerobot_clean, rlds_folder, robomimic_file
from democli.synth import make_episode

REAL = [
    "lerobot/reachy2_apple_storage_v30",
    "lerobot/unitree_g1_inspire_v21",
    "lerobot/dobot_cr5_v21",
    "lerobot/dobot_cr5_v21 without videos",
    "rlds/bridge_debug",
]
UNREADABLE = {
    "robosuite/lift_panda_v1.hdf5": "robosuite raw demonstration file",
    "robosuite/sawyer_lift_v03.hdf5": "legacy robosuite 0.x demonstration file",
}
EXPORTS = ["lerobot", "rlds", "robomimic", "act", "diffusion-policy"]


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "democli", *map(str, args)],
        check=False,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(ROOT / "src"), "PATH": ""},
    )


def round_trip(path: Path, tmp_path: Path, *extra) -> dict:
    """infer then validate through the CLI, as a user would; the validate JSON report."""
    infer = _cli("contract", "infer", path)
    assert infer.returncode == 0, infer.stderr
    assert "Traceback" not in infer.stderr
    draft = tmp_path / "draft.yaml"
    draft.write_text(infer.stdout)
    proc = _cli("validate", path, "--contract", draft, "--no-cache", "--report-format", "json", *extra)
    assert proc.returncode in (0, 1), proc.stderr
    report = json.loads(proc.stdout)
    schema = [f for f in report["findings"] if f["code"].startswith("S")]
    assert schema == [], f"the unedited draft gives schema findings:\n{infer.stdout}\n{schema}"
    return report


@pytest.mark.parametrize("sample", REAL)
def test_real_samples_round_trip_without_schema_findings(sample, tmp_path):
    name, _, variant = sample.partition(" ")
    path = shared_data(name)
    if variant == "without videos":
        copy = tmp_path / Path(name).name
        shutil.copytree(path, copy, ignore=shutil.ignore_patterns("videos"))
        path = copy
    report = round_trip(path, tmp_path)
    assert report["episodes"]["checked"] > 0


@pytest.mark.parametrize("sample", sorted(UNREADABLE))
def test_unreadable_real_samples_are_exit_2_with_what_they_hold(sample):
    proc = _cli("contract", "infer", shared_data(sample))
    assert proc.returncode == 2 and proc.stdout == ""
    assert UNREADABLE[sample] in proc.stderr and " holds: data/" in proc.stderr and "Traceback" not in proc.stderr


def _episodes(n=3):
    return [make_episode(11, i)[0] for i in range(n)]


def _canonical(tmp_path):
    from democli.synth import synthesize

    synthesize(tmp_path / "raw", episodes=4, seed=11, faults="none")
    return tmp_path / "raw"


def _seed_variant(tmp_path):
    from democli.formats.writer import write_episode

    folder = tmp_path / "variant"
    folder.mkdir()
    for i, ep in enumerate(_episodes()):
        write_episode(
            folder / f"ep{i}.h5",
            timestamps=ep.timestamps,
            observations=ep.observations,
            actions=ep.actions["delta_ee"],
            metadata=None,
        )
        with h5py.File(folder / f"ep{i}.h5", "r+") as f:
            f.attrs["task_id"] = "pick"
    return folder


def _grouped(tmp_path):
    path = tmp_path / "many.h5"
    with h5py.File(path, "w") as f:
        for i, ep in enumerate(_episodes()):
            g = f.create_group(f"episode_{i:06d}")
            for k, v in ep.observations.items():
                g.create_dataset(f"obs/{k}", data=v)
            g.create_dataset("actions", data=ep.actions["delta_ee"])
            g.create_dataset("timestamps", data=ep.timestamps)
            g.create_dataset("metadata", data=json.dumps({"task_id": "t", "success": True}))
    return path


def _robomimic(tmp_path):
    return robomimic_file(tmp_path / "demos.hdf5", _episodes())


def _mimicgen(tmp_path):
    path = robomimic_file(tmp_path / "mimicgen.hdf5", _episodes())
    with h5py.File(path, "r+") as f:
        for name in f["data"]:
            n = f[f"data/{name}/actions"].shape[0]
            f.create_dataset(
                f"data/{name}/obs/datagen_info/eef_pose", data=np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
            )
    return path


def _aloha(compressed):
    def make(tmp_path):
        folder = tmp_path / "aloha"
        folder.mkdir()
        for i, ep in enumerate(_episodes(2)):
            aloha_file(folder / f"episode_{i}.hdf5", ep, compressed=compressed)
        return folder

    return make


def _rlds(tmp_path):
    return rlds_folder(tmp_path, {"train": 3, "val": 1})[0]


def _lerobot_v30_with_video(tmp_path):
    return lerobot_clean(tmp_path)


SYNTHETIC = {
    "canonical": _canonical,
    "seed variant": _seed_variant,
    "grouped": _grouped,
    "robomimic": _robomimic,
    "robomimic nested obs": _mimicgen,
    "aloha": _aloha(False),
    "aloha jpeg": _aloha(True),
    "rlds": _rlds,
    "lerobot v3.0 with video": _lerobot_v30_with_video,
}


@pytest.mark.parametrize("layout", sorted(SYNTHETIC))
def test_synthetic_layouts_round_trip_without_schema_findings(layout, tmp_path):
    path = SYNTHETIC[layout](tmp_path)
    report = round_trip(path, tmp_path)
    assert report["episodes"]["checked"] > 0


@pytest.fixture(scope="module")
def version(tmp_path_factory) -> Path:
    from democli.pipeline import RunOptions
    from democli.pipeline.normalize import normalize
    from democli.pipeline.split import split
    from democli.pipeline.validate import validate
    from democli.synth import synthesize

    run = RunOptions(workers=1, cache_dir=None)
    base = tmp_path_factory.mktemp("exports")
    synthesize(base / "raw", episodes=10, seed=5, faults="none")
    validate(base / "raw", out=base / "01-validate", run=run)
    split(base / "01-validate", out=base / "05-split", run=run)
    normalize(base / "05-split", out=base / "06-normalize", run=run)
    return base / "06-normalize"


def test_a_version_folder_round_trips(version, tmp_path):
    report = round_trip(version, tmp_path, "--new-contract")  # a version holds the contract it was made with
    assert report["episodes"]["checked"] == 10


@pytest.mark.parametrize("to", EXPORTS)
def test_democlis_own_exports_round_trip(to, version, tmp_path):
    from democli.pipeline import RunOptions
    from democli.pipeline.export import export

    out = tmp_path / f"07-export-{to}"
    export(version, to=to, out=out, run=RunOptions(workers=1, cache_dir=None))
    infer = _cli("contract", "infer", _readable(out, to))
    assert infer.returncode == 0, infer.stderr
    if to != "rlds":  # an RLDS export is read from its dataset folder, named after the dataset
        assert f'contract: "dataset-07-export-{to}"' in infer.stdout
    round_trip(_readable(out, to), tmp_path)


# -- the round-trip property (issue 17, item 17): export, infer, validate adds no finding ---------


def _run():
    from democli.pipeline import RunOptions

    return RunOptions(workers=1, cache_dir=None)


def _readable(out: Path, to: str) -> Path:
    """The folder democli's readers open for an export: the RLDS dataset folder, else OUT."""
    return next(out.glob("*/*/dataset_info.json")).parent if to == "rlds" else out


def _codes(report: dict) -> set[str]:
    return {f["code"] for f in report["findings"]}


def _with_rewards(tmp_path: Path) -> Path:
    """A robomimic file whose demos hold dense rewards and dones (robomimic's own datasets do)."""
    path = robomimic_file(tmp_path / "rewarded.hdf5", _episodes(4))
    with h5py.File(path, "r+") as f:
        for i, name in enumerate(sorted(f["data"])):
            n = f[f"data/{name}/actions"].shape[0]
            done = np.zeros(n, dtype=np.int64)
            done[-1] = 1
            f.create_dataset(f"data/{name}/rewards", data=np.linspace(0.0, 1.0, n) * (i + 1))
            f.create_dataset(f"data/{name}/dones", data=done)
    return path


def _dobot_without_videos(tmp_path: Path) -> Path:
    copy = tmp_path / "dobot_cr5_v21"
    shutil.copytree(shared_data("lerobot/dobot_cr5_v21"), copy, ignore=shutil.ignore_patterns("videos"))
    return copy


# Every real sample with actions (dobot's 480x640 camera makes every export gigabytes of pixels:
# the test uses it without its videos; make test-interop's interop-real takes it with them), and
# a robomimic file with rewards and dones.
SOURCES = {
    "lerobot/reachy2_apple_storage_v30": lambda tmp: shared_data("lerobot/reachy2_apple_storage_v30"),
    "lerobot/unitree_g1_inspire_v21": lambda tmp: shared_data("lerobot/unitree_g1_inspire_v21"),
    "lerobot/dobot_cr5_v21 without videos": _dobot_without_videos,
    "rlds/bridge_debug": lambda tmp: shared_data("rlds/bridge_debug"),
    "robomimic with rewards": _with_rewards,
}


@pytest.fixture(scope="module", params=sorted(SOURCES))
def first_version(request, tmp_path_factory):
    """(the source validated with its unedited inferred draft and cleaned with make dataset's
    repairs, as export gets it; the codes validate found in the source)."""
    from democli.infer import infer_contract
    from democli.pipeline.clean import clean
    from democli.pipeline.validate import validate

    tmp = tmp_path_factory.mktemp("source")
    path = SOURCES[request.param](tmp)
    draft = tmp / "draft.yaml"
    draft.write_text(infer_contract(path).text)
    result = validate(path, contract=draft, out=tmp / "v1", run=_run())
    clean(tmp / "v1", out=tmp / "v2", repairs=("quaternions", "resample", "retime"), run=_run())
    return tmp / "v2", _codes(result.report)


@pytest.mark.parametrize("to", EXPORTS)
def test_round_trip_adds_no_finding_on_every_sample_and_format(first_version, to, tmp_path):
    from democli.infer import infer_contract
    from democli.pipeline.export import export
    from democli.pipeline.validate import validate

    v1, before = first_version
    out = tmp_path / f"x-{to}"
    export(v1, to=to, out=out, run=_run())
    target = _readable(out, to)
    draft = tmp_path / "again.yaml"
    draft.write_text(infer_contract(target).text)
    report = validate(target, contract=draft, run=_run()).report
    assert report["episodes"]["checked"] > 0
    after = _codes(report)
    assert after <= before, (sorted(after - before), [f for f in report["findings"] if f["code"] not in before][:5])


def test_rewards_and_dones_are_read_as_steps_and_carried_by_the_exports_that_hold_them(tmp_path):
    import pyarrow.parquet as pq

    from democli.formats import open_input
    from democli.infer import infer_contract
    from democli.pipeline.export import export
    from democli.pipeline.validate import validate

    path = _with_rewards(tmp_path)
    with h5py.File(path, "r") as f:
        truth = {d: (f[f"data/{d}/rewards"][()], f[f"data/{d}/dones"][()]) for d in sorted(f["data"])}
    inp = open_input(path)
    with inp.open(inp.refs[1]) as ep:
        assert ep.paths("steps") == ["steps/done", "steps/reward"]
        assert "observations/rewards" not in ep.arrays and np.array_equal(ep.read("steps/reward"), truth["demo_1"][0])
    text = infer_contract(path).text
    assert "rewards" not in text and "dones" not in text  # neither an observation nor an action
    validate(path, contract=_write(tmp_path / "c.yaml", text), out=tmp_path / "v1", run=_run())
    v1 = tmp_path / "v1"
    results = {to: export(v1, to=to, out=tmp_path / to, run=_run()) for to in EXPORTS}
    emap = json.loads((tmp_path / "robomimic" / "episode_map.json").read_text())["episodes"]
    demo_of = {eid: eid for eid in emap}  # IN is the one file: an episode's id is its demo
    assert sorted(demo_of) == sorted(truth)
    with h5py.File(tmp_path / "robomimic" / "dataset.hdf5", "r") as f:
        for eid, place in emap.items():
            r, d = truth[demo_of[eid]]
            assert np.array_equal(f[f"data/{place['demo']}/rewards"][()], r)
            assert np.array_equal(f[f"data/{place['demo']}/dones"][()], d)
    rlds = open_input(_readable(tmp_path / "rlds", "rlds"))
    got = {}
    for ref in rlds.refs:
        with rlds.open(ref) as ep:
            got[json.loads(ep.metadata_raw)["episode_id"]] = (ep.read("steps/reward"), ep.read("steps/done"))
    for eid, (r, d) in got.items():
        assert np.allclose(r, truth[demo_of[eid]][0].astype(np.float32)) and np.array_equal(d, truth[demo_of[eid]][1])
    rows = pq.read_table(sorted((tmp_path / "lerobot" / "data").rglob("*.parquet"))[0]).to_pydict()
    lemap = json.loads((tmp_path / "lerobot" / "episode_map.json").read_text())["episodes"]
    for eid, place in lemap.items():
        mine = [i for i, e in enumerate(rows["episode_index"]) if e == place["index"]]
        r, d = truth[demo_of[eid]]
        assert np.allclose([rows["next.reward"][i] for i in mine], r.astype(np.float32))
        assert [rows["next.done"][i] for i in mine] == d.astype(bool).tolist()
    dp = open_input(tmp_path / "diffusion-policy")
    assert dp.format == "diffusion-policy"
    dmap = json.loads((tmp_path / "diffusion-policy" / "episode_map.json").read_text())["episodes"]
    for eid, place in dmap.items():
        with dp.open(dp.refs[place["index"]]) as ep:
            assert np.allclose(ep.read("steps/reward"), truth[demo_of[eid]][0].astype(np.float32))
    # ACT holds no per-step signal: it says so; the others carry both and say nothing.
    assert {e["field"] for e in results["act"].not_carried} >= {"steps/reward", "steps/done"}
    for to in ("lerobot", "rlds", "robomimic", "diffusion-policy"):
        assert not [e for e in results[to].not_carried if e["field"].startswith(("steps/", "rewards"))], to


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_a_real_rlds_samples_step_fields_are_carried_or_named(tmp_path):
    # BridgeData: steps/reward and is_terminal are per-step signals the RLDS export writes back as
    # they are (all 0 and False: the episodes are cut to 10 steps); discount and language_embedding
    # no contract key reads, so every export names them instead of dropping them silently.
    from democli.formats import open_input
    from democli.infer import infer_contract
    from democli.pipeline.export import export
    from democli.pipeline.validate import validate

    src = shared_data("rlds/bridge_debug")
    draft = _write(tmp_path / "c.yaml", infer_contract(src).text)
    validate(src, contract=draft, out=tmp_path / "v1", run=_run())
    inp = open_input(src)
    with inp.open(inp.refs[0]) as ep:
        assert ep.paths("steps") == ["steps/done", "steps/reward"]
        want_reward, want_done = ep.read("steps/reward"), ep.read("steps/done")
    assert not want_done.any()  # cut episodes: no terminal step, and the export must not invent one
    for to in ("rlds", "act"):
        r = export(tmp_path / "v1", to=to, out=tmp_path / to, run=_run())
        named = {e["field"] for e in r.not_carried}
        assert {"steps/discount", "steps/language_embedding"} <= named
        assert ("steps/reward" in named) == (to == "act")
    back = open_input(_readable(tmp_path / "rlds", "rlds"))
    emap = json.loads((tmp_path / "rlds" / "episode_map.json").read_text())["episodes"]
    first = next(ref for ref in back.refs if ref.locator == emap[inp.refs[0].id]["locator"])
    with back.open(first) as ep:
        assert np.array_equal(ep.read("steps/reward"), want_reward) and np.array_equal(ep.read("steps/done"), want_done)


def test_rlds_verification_compares_the_sources_reward_and_done(tmp_path):
    # The comparison make test-interop runs after tensorflow-datasets loads an export, fed here
    # with the same steps read back by democli's reader: equal passes, one changed reward is named.
    from democli.exporters import Mismatch
    from democli.exporters.check import SourceEpisodes
    from democli.exporters.rlds import _compare
    from democli.formats import open_input
    from democli.infer import infer_contract
    from democli.pipeline.export import export
    from democli.pipeline.validate import validate

    path = _with_rewards(tmp_path)
    validate(path, contract=_write(tmp_path / "c.yaml", infer_contract(path).text), out=tmp_path / "v1", run=_run())
    export(tmp_path / "v1", to="rlds", out=tmp_path / "rlds", run=_run())
    back = open_input(_readable(tmp_path / "rlds", "rlds"))
    src = SourceEpisodes(tmp_path / "v1")
    with back.open(back.refs[0]) as ep:
        meta = json.loads(ep.metadata_raw)
        cols = {k: ep.read(k) for k in ("observations/state", "actions/action", "steps/reward")}
        cols["measured"] = ep.read("timestamps").astype(np.float32)  # the export's clock, read as timestamps
        cols.update({k: ep.read(k).astype(bool) for k in ("steps/is_first", "steps/is_last", "steps/done")})
    n = len(cols["actions/action"])

    def got(reward):
        steps = [
            {
                "observation": {
                    "state": cols["observations/state"][i],
                    "timestamp_measured": cols["measured"][i],
                },
                "action": cols["actions/action"][i],
                "is_first": cols["steps/is_first"][i],
                "is_last": cols["steps/is_last"][i],
                "is_terminal": cols["steps/done"][i],
                "reward": reward[i],
                "language_instruction": meta.get("language_instruction", "").encode(),
            }
            for i in range(n)
        ]
        success = meta.get("success")
        code = -1 if success is None else int(success)
        return {"steps": steps, "episode_metadata": {"episode_id": meta["episode_id"].encode(), "success": code}}

    assert _compare(meta["episode_id"], got(cols["steps/reward"]), src, {}) == n
    changed = cols["steps/reward"].copy()
    changed[3] += 1.0
    with pytest.raises(Mismatch) as err:
        _compare(meta["episode_id"], got(changed), src, {})
    assert "steps/reward" in str(err.value) and "3" in str(err.value)


def test_clean_resample_keeps_the_per_step_signals(tmp_path):
    # A wall-clock episode with its reward and done per step (/steps/<signal> in the canonical
    # layout): clean's resample puts them on the grid with the nearest sample, never interpolated.
    from conftest import CONTRACT
    from democli.formats import open_input
    from democli.pipeline.clean import clean
    from democli.pipeline.validate import validate
    from test_clock import jittered

    raw = tmp_path / "raw"
    raw.mkdir()
    wall, _obs, _acts = jittered(raw, 0, np.random.default_rng(0))  # jitter and a 0.25 s gap: T102
    n = len(wall)
    reward = np.arange(n, dtype=np.float64) / n
    done = np.zeros(n, dtype=np.int64)
    done[-1] = 1
    with h5py.File(raw / "episode_000000.h5", "r+") as f:
        f.create_dataset("steps/reward", data=reward)
        f.create_dataset("steps/done", data=done)
    validate(raw, contract=CONTRACT, out=tmp_path / "v1", run=_run())
    clean(tmp_path / "v1", out=tmp_path / "v2", repairs=("resample",), run=_run())
    inp = open_input(tmp_path / "v2")
    with inp.open(inp.refs[0]) as ep:
        ticks = ep.read("timestamps")
        assert np.allclose(np.diff(ticks), 0.1) and not np.allclose(np.diff(wall), 0.1)  # resampled onto 10 Hz
        nearest = np.abs(wall[None, :] - ticks[:, None]).argmin(axis=1)
        assert np.array_equal(ep.read("steps/reward"), reward[nearest])
        assert np.array_equal(ep.read("steps/done"), done[nearest]) and ep.read("steps/done")[-1] == 1
