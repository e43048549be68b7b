"""democli export: every format written from a synthetic version and read back, value by value,
with democli's own readers, pyarrow, h5py and zarr 2. The real consumers (lerobot,
tensorflow-datasets, robomimic) load the same exports in `make test-interop`."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from democli.errors import InputError, OutputExistsError, UsageError
from democli.exporters import Mismatch
from democli.exporters.check import SourceEpisodes
from democli.pipeline import RunOptions
from democli.pipeline.export import export

RUN = RunOptions(workers=2, cache_dir=None)


@pytest.fixture(scope="module")
def version(tmp_path_factory) -> Path:
    """A clean synthetic version with splits.json and stats.json (read-only: copy before writing)."""
    from democli.pipeline.normalize import normalize
    from democli.pipeline.split import split
    from democli.pipeline.validate import validate
    from democli.synth import synthesize

    base = tmp_path_factory.mktemp("export")
    synthesize(base / "raw", episodes=10, seed=5, faults="none", workers=2)
    validate(base / "raw", out=base / "v1", run=RUN)
    split(base / "v1", out=base / "v2", run=RUN)
    normalize(base / "v2", out=base / "v3", run=RUN)
    return base / "v3"


@pytest.fixture(scope="module")
def source(version) -> SourceEpisodes:
    return SourceEpisodes(version)


def _splits(version: Path) -> dict[str, str]:
    return json.loads((version / "splits.json").read_text())["episodes"]


def _order(version: Path) -> list[str]:
    s = _splits(version)
    return sorted(s, key=lambda i: (("train", "val", "test").index(s[i]), i))


def _map(out: Path) -> dict:
    return json.loads((out / "episode_map.json").read_text())["episodes"]


# -- LeRobot v3.0 ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lerobot_out(version, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lr") / "lerobot"
    export(version, to="lerobot", out=out, run=RUN)
    return out


def test_lerobot_info_follows_v3(lerobot_out, version, source):
    info = json.loads((lerobot_out / "meta" / "info.json").read_text())
    order = _order(version)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None and info["robot_type"] == "franka-panda"
    assert info["total_episodes"] == len(order)
    assert info["total_frames"] == sum(source.frames(i).frames for i in order)
    feats = info["features"]
    assert feats["observation.state"]["shape"] == [14] and feats["action"]["shape"] == [7]
    assert feats["observation.state"]["names"][:2] == ["joint_positions.0", "joint_positions.1"]
    assert feats["action"]["names"][-1] == "gripper.0"
    assert feats["observation.images.wrist"] == {
        "dtype": "image",
        "shape": [96, 96, 3],
        "names": ["height", "width", "channels"],
    }
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[k]["shape"] == [1]
    n_train = sum(1 for s in _splits(version).values() if s == "train")
    assert info["splits"]["train"] == f"0:{n_train}"


def test_lerobot_data_equals_the_source(lerobot_out, version, source):
    import pyarrow as pa
    import pyarrow.parquet as pq
    from PIL import Image

    table = pq.read_table(lerobot_out / "data" / "chunk-000" / "file-000.parquet")
    assert table.schema.field("observation.state").type == pa.list_(pa.float32(), 14)
    assert table.schema.field("observation.images.wrist").type == pa.struct(
        [("bytes", pa.binary()), ("path", pa.string())]
    )
    assert table.schema.field("timestamp").type == pa.float32()
    emap = _map(lerobot_out)
    order = _order(version)
    assert [k for k, _ in sorted(emap.items(), key=lambda kv: kv[1]["index"])] == order
    ep_col = table.column("episode_index").to_numpy()
    assert (table.column("index").to_numpy() == np.arange(len(table))).all()
    for eid in order:
        rows = np.flatnonzero(ep_col == emap[eid]["index"])
        want = source.frames(eid)
        state = np.stack(table.column("observation.state").to_numpy(zero_copy_only=False)[rows])
        action = np.stack(table.column("action").to_numpy(zero_copy_only=False)[rows])
        assert np.array_equal(state, want.state) and np.array_equal(action, want.action)
        frame = table.column("frame_index").to_numpy()[rows]
        ts = table.column("timestamp").to_numpy()[rows]
        assert np.array_equal(ts, (frame / 10.0).astype(np.float32))
        png = table.column("observation.images.wrist")[int(rows[3])].as_py()["bytes"]
        assert np.array_equal(np.asarray(Image.open(io.BytesIO(png))), source.images(eid)["wrist"][3])


def test_lerobot_meta_files(lerobot_out, version):
    import pyarrow.parquet as pq

    tasks = pq.read_table(lerobot_out / "meta" / "tasks.parquet")
    assert tasks.column_names == ["task_index", "task"]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    eps = pq.read_table(lerobot_out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in eps] == list(range(len(eps)))
    assert eps[0]["dataset_from_index"] == 0
    assert all(a["dataset_to_index"] == b["dataset_from_index"] for a, b in zip(eps, eps[1:]))
    assert {"stats/action/q99", "stats/observation.state/std", "data/chunk_index", "tasks"} <= set(eps[0])
    stats = json.loads((lerobot_out / "meta" / "stats.json").read_text())
    src = json.loads((version / "stats.json").read_text())["features"]
    assert stats["action"]["mean"][:6] == src["actions/delta_ee"]["mean"]  # train stats carried
    assert len(stats["action"]["mean"]) == 7  # the gripper (policy none) measured by export
    assert np.asarray(stats["observation.images.wrist"]["mean"]).shape == (3, 1, 1)
    assert json.loads((lerobot_out / "splits.json").read_text()) == json.loads((version / "splits.json").read_text())


def test_lerobot_export_reads_back_with_democlis_reader(lerobot_out, version, source):
    from democli.formats import open_input

    inp = open_input(lerobot_out)
    assert inp.format == "lerobot" and len(inp.refs) == len(_order(version))
    emap = _map(lerobot_out)
    by_index = {v["index"]: k for k, v in emap.items()}
    ref = inp.refs[1]
    with inp.open(ref) as ep:
        eid = by_index[int(ref.locator)]
        assert np.array_equal(ep.read("observations/state"), source.frames(eid).state)


def test_separate_layout_has_train_stats_in_every_split(version, tmp_path):
    out = tmp_path / "sep"
    export(version, to="lerobot", out=out, split_layout="separate", run=RUN)
    present = sorted({s for s in _splits(version).values()})
    assert sorted(p.name for p in out.iterdir() if (p / "meta").is_dir()) == present
    stats = {s: (out / s / "meta" / "stats.json").read_bytes() for s in present}
    assert len(set(stats.values())) == 1
    for s in present:
        info = json.loads((out / s / "meta" / "info.json").read_text())
        assert info["splits"] == {s: f"0:{info['total_episodes']}"}
    assert (out / "README.md").is_file() and len(_map(out)) == len(_splits(version))


@pytest.mark.slow
def test_same_bytes_with_one_or_two_workers(version, tmp_path, lerobot_out):
    a, b = tmp_path / "a", lerobot_out
    export(version, to="lerobot", out=a, run=RunOptions(workers=1, cache_dir=None))
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


# -- RLDS -----------------------------------------------------------------------------------------


def test_rlds_folder_as_tfds_expects(version, tmp_path, source):
    from democli.formats import open_input

    out = tmp_path / "rlds"
    export(version, to="rlds", out=out, run=RUN)
    root = out / "raw" / "1.0.0"
    info = json.loads((root / "dataset_info.json").read_text())
    assert set(info) <= {"name", "version", "splits", "fileFormat", "description", "releaseNotes"}
    assert info["name"] == "raw" and info["fileFormat"] == "tfrecord"
    feats = json.loads((root / "features.json").read_text())
    steps = feats["featuresDict"]["features"]["steps"]
    assert steps["sequence"]["length"] == "-1"
    assert steps["pythonClassName"].endswith("dataset_feature.Dataset")
    obs = steps["sequence"]["feature"]["featuresDict"]["features"]["observation"]["featuresDict"]["features"]
    assert obs["wrist"]["image"]["encodingFormat"] == "png"
    assert obs["state"]["tensor"] == {"shape": {"dimensions": ["14"]}, "dtype": "float32", "encoding": "none"}
    counts = {s["name"]: sum(int(n) for n in s["shardLengths"]) for s in info["splits"]}
    assert counts == {s: list(_splits(version).values()).count(s) for s in counts}
    train = next(s for s in info["splits"] if s["name"] == "train")
    assert len(train["shardLengths"]) == min(4, counts["train"])
    assert (root / f"raw-train.tfrecord-00000-of-{len(train['shardLengths']):05d}").is_file()
    inp = open_input(root)  # democli's own RLDS reader checks both CRCs of every record
    emap = _map(out)
    for ref in inp.refs:
        eid = next(k for k, v in emap.items() if v["locator"] == ref.locator)
        with inp.open(ref) as ep:
            assert np.array_equal(ep.read("observations/state"), source.frames(eid).state)
            assert np.array_equal(ep.read("observations/wrist"), source.images(eid)["wrist"])


# -- robomimic, ACT, Diffusion Policy --------------------------------------------------------------


def test_robomimic_file(version, tmp_path, source):
    import h5py

    out = tmp_path / "rm"
    export(version, to="robomimic", out=out, run=RUN)
    emap = _map(out)
    with h5py.File(out / "dataset.hdf5", "r") as f:
        assert f["data"].attrs["total"] == sum(source.frames(i).frames for i in emap)
        assert json.loads(f["data"].attrs["env_args"])["env_name"] == "tabletop-pick-place"
        masks = {k: sorted(x.decode() for x in f["mask"][k][()]) for k in f["mask"]}
        for eid, place in emap.items():
            want = source.frames(eid)
            g = f["data"][place["demo"]]
            assert g.attrs["num_samples"] == want.frames
            assert np.array_equal(g["obs/joint_positions"][()], want.state[:, :7])
            assert np.array_equal(g["next_obs/ee_pose"][:-1], want.state[1:, 7:])
            assert np.array_equal(g["actions"][()], want.action)
            assert g["dones"][-1] == 1 and g["dones"][:-1].sum() == 0
            assert place["demo"] in masks[{"train": "train", "val": "valid", "test": "test"}[place["split"]]]


def test_act_layout_check_finds_a_changed_value(version, tmp_path):
    import h5py

    from democli.exporters import act

    out = tmp_path / "act"
    export(version, to="act", out=out, run=RUN)
    assert act.check_layout(out, version)["episodes"] == len(_splits(version))
    eid, place = sorted(_map(out).items(), key=lambda kv: kv[1]["index"])[1]
    with h5py.File(out / place["file"], "r+") as f:
        f["/action"][5, 2] += 1e-3
    with pytest.raises(Mismatch) as err:
        act.check_layout(out, version)
    assert (err.value.key, err.value.episode, err.value.frame) == ("/action", eid, 5)


def test_diffusion_policy_zarr_v2_with_real_zarr(version, tmp_path, source):
    zarr = pytest.importorskip("zarr")
    assert zarr.__version__.startswith("2.")
    import yaml

    from democli.exporters import diffusion_policy

    out = tmp_path / "dp"
    export(version, to="diffusion-policy", out=out, chunk=8, history=3, run=RUN)
    group = zarr.open(str(out / "replay_buffer.zarr"), mode="r")
    ends = group["meta/episode_ends"][:]
    order = _order(version)
    assert ends.tolist() == np.cumsum([source.frames(i).frames for i in order]).tolist()
    lo = int(ends[0])
    assert np.array_equal(group["data/action"][lo : int(ends[1])], source.frames(order[1]).action)
    assert np.array_equal(group["data/external"][lo : lo + 3], source.images(order[1])["external"][:3])
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert (cfg["horizon"], cfg["n_obs_steps"], cfg["n_action_steps"]) == (8, 3, 4)
    assert cfg["shape_meta"]["obs"]["wrist"] == {"shape": [3, 96, 96], "type": "rgb"}
    assert diffusion_policy.check_layout(out, version)["reader"].startswith("zarr 2.")


def test_diffusion_policy_spelled_with_an_underscore_is_the_same_format(version, tmp_path):
    from democli.exporters import canonical

    assert canonical("diffusion_policy") == "diffusion-policy" and canonical("parquet") == "parquet"
    out = tmp_path / "dp"
    export(version, to="diffusion_policy", out=out, run=RUN)
    assert json.loads((out / "export.json").read_text())["format"] == "diffusion-policy"


# -- card, refusals, CLI -----------------------------------------------------------------------------


def test_card_says_what_the_dataset_is(lerobot_out, version):
    card = (lerobot_out / "README.md").read_text()
    from democli.version import sha256_file

    assert sha256_file(version / "dataset.json") in card
    assert "CC-BY-4.0" in card and "all operators right-handed" in card
    assert "franka-panda" in card and "| train |" in card and "episodes=[" in card
    assert "## Episodes per task" in card and "| pick_block |" in card
    assert "| operator | episodes |" in card and "## Collection date range\n\n20" in card


def test_off_clock_episode_is_refused_with_a_t_code(version, tmp_path):
    import h5py

    work = tmp_path / "v"
    shutil.copytree(version, work)
    victim = sorted((work / "episodes").glob("*.h5"))[2]
    data = victim.read_bytes()
    victim.unlink()
    victim.write_bytes(data)  # break the hard link before changing it
    with h5py.File(victim, "r+") as f:
        ts = f["timestamps"][()]
        ts[40:] += 0.05  # half a period late from frame 40 on
        f["timestamps"][...] = ts
    with pytest.raises(InputError) as err:
        export(work, to="robomimic", out=tmp_path / "out", strict=True, run=RUN)
    # the later, longer run of frames sets the grid, so the 40 frames before the jump are off it
    assert "T110" in str(err.value) and victim.stem in str(err.value) and "40 frames in 0-39" in str(err.value)
    assert not (tmp_path / "out").exists()
    # By default the episode is left out and named in the export's report; the rest is exported.
    result = export(work, to="robomimic", out=tmp_path / "out", run=RUN)
    assert [(f["code"], f["episode"]) for f in result.report["findings"]] == [("T110", victim.stem)]
    assert victim.stem not in json.loads((tmp_path / "out" / "episode_map.json").read_text())["episodes"]


def test_existing_out_needs_force(version, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(OutputExistsError):
        export(version, to="act", out=out, run=RUN)
    with pytest.raises(OutputExistsError, match="not a democli export"):
        export(version, to="act", out=out, run=RunOptions(workers=2, cache_dir=None, force=True))
    (out / "keep.txt").unlink()
    export(version, to="act", out=out, run=RUN.__class__(workers=2, cache_dir=None, force=True))
    export(version, to="act", out=out, run=RUN.__class__(workers=2, cache_dir=None, force=True))
    assert (out / "export.json").is_file() and not list(tmp_path.glob(".o.*"))


def test_cli_refusals_and_verify_without_consumer(version, tmp_path):
    from typer.testing import CliRunner

    from democli.cli.app import app

    r = CliRunner().invoke(app, ["export", str(version), "--to", "parquet", "-o", str(tmp_path / "x")])
    assert r.exit_code == 2 and "--to must be one of lerobot, rlds, robomimic, act, diffusion-policy" in r.output
    r = CliRunner().invoke(app, ["export", str(version), "--to", "act", "--video", "-o", str(tmp_path / "x")])
    assert r.exit_code == 2 and "--video is not supported by --to act" in r.output
    with pytest.raises(UsageError):
        export(version, to="rlds", out=tmp_path / "y", chunk=0, run=RUN)
    pytest.importorskip("h5py")
    try:
        import robomimic  # noqa: F401

        pytest.skip("robomimic is installed here; the not-installed message cannot be shown")
    except ImportError:
        pass
    r = CliRunner().invoke(
        app,
        [
            "export",
            str(version),
            "--to",
            "robomimic",
            "--verify",
            "-o",
            str(tmp_path / "z"),
            "--report-format",
            "json",
            "--workers",
            "2",
        ],
    )
    # Without the consumer nothing is verified, so nothing is written and the run says what to install.
    assert r.exit_code == 2, r.output
    assert "robomimic is not installed" in r.output and "pip install 'democli[robomimic]'" in r.output
    assert not (tmp_path / "z").exists()


def test_loader_windows(version):
    torch = pytest.importorskip("torch", reason="the loader needs torch (not a dev dependency)")
    if torch.__version__.split("+")[0] != "2.13.0":
        pytest.skip(f"torch {torch.__version__} is not the tested 2.13.0")
    from democli.loader import EpisodeDataset

    ds = EpisodeDataset(version, split="train", chunk=4, history=2, normalize=False)
    item = ds[0]
    assert item["observation.state"].shape == (2, 14) and item["action"].shape == (4, 7)
    assert bool(item["observation_pad"][0]) and not bool(item["observation_pad"][1])


@pytest.mark.slow
@pytest.mark.parametrize("codec", ["h264", "libsvtav1"])
def test_lerobot_video_frames_and_timestamps(version, tmp_path, source, codec):
    av = pytest.importorskip("av")
    import pyarrow.parquet as pq

    out = tmp_path / "v"
    export(version, to="lerobot", out=out, video=True, codec=codec, run=RUN)
    info = json.loads((out / "meta" / "info.json").read_text())
    ft = info["features"]["observation.images.wrist"]
    assert ft["dtype"] == "video" and ft["info"]["video.codec"] == {"h264": "h264", "libsvtav1": "av1"}[codec]
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    assert "observation.images.wrist" not in data.column_names
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    with av.open(str(out / "videos" / "observation.images.wrist" / "chunk-000" / "file-000.mp4")) as f:
        stream = f.streams.video[0]
        frames = [(float(fr.pts * stream.time_base), fr.to_ndarray(format="rgb24")) for fr in f.decode(video=0)]
    assert len(frames) == info["total_frames"]
    order = _order(version)
    for e in (eps[0], eps[-1]):
        lo, hi = e["videos/observation.images.wrist/from_timestamp"], e["videos/observation.images.wrist/to_timestamp"]
        assert hi - lo == pytest.approx(e["length"] / 10.0)
        k = round(lo * 10)
        assert frames[k][0] == pytest.approx(lo, abs=1e-4)
        want = source.images(order[e["episode_index"]])["wrist"]
        err = np.abs(frames[k + 3][1].astype(float) - want[3]).mean()
        assert err < SourceEpisodes.video_tolerance, err


def test_vectors_follow_the_export_block_and_fall_back_without_one():
    import re

    from democli.contract import parse_contract
    from democli.exporters.vectors import layout_of

    from conftest import CONTRACT

    text = CONTRACT.read_text()
    lay = layout_of(parse_contract(text))
    assert [p.path for p in lay.state] == ["observations/joint_positions", "observations/ee_pose"]
    assert [(p.start, p.stop) for p in lay.action] == [(0, 6), (6, 7)]
    assert lay.images == (("observations/image_wrist", "wrist"), ("observations/image_external", "external"))
    bare = parse_contract(re.sub(r"\nexport:.*?\nrules:", "\nrules:", text, flags=re.S))
    lay = layout_of(bare)
    assert [p.path for p in lay.state] == ["observations/ee_pose", "observations/joint_positions"]
    assert [p.path for p in lay.action] == ["actions/delta_ee", "actions/gripper"]
    assert [cam for _p, cam in lay.images] == ["external", "wrist"]


def test_clock_rules():
    from democli.exporters.vectors import clock_problem

    t = np.arange(50) / 10.0 + 1e9
    assert clock_problem(t + np.random.default_rng(0).uniform(-0.02, 0.02, 50), 10.0, 2.0) is None
    gap = np.concatenate([t[:20], t[20:] + 0.3])
    assert clock_problem(gap, 10.0, 2.0)["code"] == "T102"
    drift = np.arange(50) / 9.5
    p = clock_problem(drift, 10.0, 2.0)
    # 5 % slow in regular steps: another clock (retime), not jitter
    assert p["code"] == "T109" and p["repair"] == "retime" and p["frames"] == [0, 49]
    jitter = t + np.concatenate([np.zeros(25), np.full(25, 0.04)]) + np.random.default_rng(1).uniform(-0.01, 0.01, 50)
    jitter[10] += 0.06
    p = clock_problem(jitter, 10.0, 2.0)
    assert p["code"] == "T110" and p["repair"] == "resample"


# -- two exports to one OUT at once -----------------------------------------------------------------


def _export_child(argv: list[str], stop_at: str) -> None:
    import os

    from democli.version import STOP_ENV

    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    os.environ[STOP_ENV] = stop_at
    from democli.cli.app import app

    try:
        app(argv, prog_name="democli", standalone_mode=True)
    except SystemExit as e:
        os._exit(e.code if isinstance(e.code, int) else 1)
    os._exit(0)


def _stopped(pid: int) -> bool:
    with open(f"/proc/{pid}/stat", "rb") as f:
        return f.read().rsplit(b")", 1)[1].split()[0] == b"T"


def test_two_exports_to_one_out_one_proceeds_the_other_names_the_holder(version, tmp_path):
    """The first export freezes (SIGSTOP at its first sidecar) holding OUT's lock; the second,
    run meanwhile, is refused naming the holder's pid; the first then finishes as if alone."""
    import multiprocessing as mp
    import os
    import signal
    import socket
    import time

    from typer.testing import CliRunner

    from democli.cli.app import app

    out = tmp_path / "lerobot"
    argv = ["export", str(version), "--to", "lerobot", "-o", str(out), "-j", "0"]
    first = mp.get_context("fork").Process(target=_export_child, args=(argv, "sidecar:1"))
    first.start()
    try:
        deadline = time.monotonic() + 60
        while not _stopped(first.pid):
            assert first.exitcode is None and time.monotonic() < deadline, "the first export never paused"
            time.sleep(0.01)
        r = CliRunner().invoke(app, argv)
        assert r.exit_code == 2
        assert r.output == (
            f"Error: {out} is being written by another democli run "
            f"(pid {first.pid} on {socket.gethostname()})\n"
            "  wait for it to finish, or remove the lock file if that process is gone\n"
        )
        assert not out.exists()
    finally:
        os.kill(first.pid, signal.SIGCONT)
        first.join(60)
    assert first.exitcode == 0
    assert (out / "export.json").is_file() and (out / "reports" / "export.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no lock, no tmp
    assert CliRunner().invoke(app, argv).exit_code == 2  # now it exists: a third needs --force


def test_an_export_and_a_version_writer_take_the_same_lock(version, tmp_path):
    import os

    from democli.errors import LockedError
    from democli.version import VersionWriter, build_manifest

    out = tmp_path / "out"
    with VersionWriter(out) as writer:
        with pytest.raises(LockedError, match=rf"^{out} is being written by another democli run \(pid {os.getpid()} "):
            export(version, to="lerobot", out=out, run=RunOptions(workers=0, cache_dir=None))
        writer.commit(
            build_manifest(
                name="x",
                contract={"name": "c", "version": "1", "sha256": "0" * 64},
                parent=None,
                stage={"command": "validate", "options": {}, "democli": "0"},
                sidecars={},
                episodes=[],
            )
        )
    assert not (tmp_path / ".out.lock").exists()


# -- what an export carries from its source, and the round trip ------------------------------------


def _codes(report: dict) -> set[str]:
    return {f["code"] for f in report["findings"]}


def _readable(out: Path, to: str) -> Path:
    """The folder democli's readers open for an export: the RLDS dataset folder, else OUT."""
    return next(out.glob("*/*/dataset_info.json")).parent if to == "rlds" else out


def _round_trip(version: Path, to: str, tmp_path: Path) -> tuple[set[str], Path, str]:
    """(codes validate finds in the export with the draft infer made of it, OUT, the draft)."""
    from democli.infer import infer_contract
    from democli.pipeline.validate import validate

    out = tmp_path / f"x-{to}"
    export(version, to=to, out=out, run=RUN)
    target = _readable(out, to)
    draft = tmp_path / f"{to}.yaml"
    draft.write_text(infer_contract(target).text)
    return _codes(validate(target, contract=draft, run=RUN).report), out, draft.read_text()


@pytest.fixture(scope="module")
def source_codes(version) -> set[str]:
    from democli.pipeline.validate import validate

    return _codes(validate(version, run=RUN).report)


@pytest.mark.parametrize("to", ["lerobot", "rlds", "robomimic", "act"])
def test_round_trip_adds_no_finding(version, source_codes, tmp_path, to):
    # export -> contract infer -> validate finds nothing the source did not have: no F205 for the
    # train-only LeRobot stats (info.json stats_cover), no F210 (the measured clock travels).
    after, out, _draft = _round_trip(version, to, tmp_path)
    assert after <= source_codes, sorted(after - source_codes)
    if to == "lerobot":
        info = json.loads((out / "meta" / "info.json").read_text())
        n_train = sum(1 for s in _splits(version).values() if s == "train")
        assert info["stats_cover"]["split"] == "train" and info["stats_cover"]["episode_index"] == [0, n_train]


def test_f205_still_catches_stale_stats_on_the_covered_episodes(lerobot_out, tmp_path):
    # The mark narrows F205 to the train rows; it does not switch it off.
    from democli.infer import infer_contract
    from democli.pipeline.validate import validate

    work = tmp_path / "lr"
    shutil.copytree(lerobot_out, work)
    path = work / "meta" / "stats.json"
    stats = json.loads(path.read_text())
    stats["action"]["count"] = [stats["action"]["count"][0] + 1]
    path.write_text(json.dumps(stats))
    draft = tmp_path / "c.yaml"
    draft.write_text(infer_contract(work).text)
    found = [f for f in validate(work, contract=draft, run=RUN).report["findings"]]
    assert [(f["code"], f["key"]) for f in found] == [("F205", "action")]


def _unlabelled(version: Path, tmp_path: Path, victim_index: int = 1) -> tuple[Path, str]:
    """A copy of the version whose one episode has no success label (the metadata field removed)."""
    import h5py

    work = tmp_path / "v"
    shutil.copytree(version, work)
    victim = sorted((work / "episodes").glob("*.h5"))[victim_index]
    data = victim.read_bytes()
    victim.unlink()
    victim.write_bytes(data)  # break the hard link before changing it
    with h5py.File(victim, "r+") as f:
        meta = json.loads(f.attrs["metadata"])
        assert isinstance(meta.pop("success"), bool)
        f.attrs["metadata"] = json.dumps(meta)
    return work, victim.stem


def test_success_is_three_valued_in_every_export(version, tmp_path):
    import h5py
    import pyarrow.parquet as pq

    from democli.formats import open_input

    work, victim = _unlabelled(version, tmp_path)
    src = SourceEpisodes(version)
    truth = {eid: src.frames(eid).metadata["success"] for eid in _splits(version)}
    truth[victim] = None
    assert {True, False} <= set(truth.values())  # the synthetic data has both, so each value is seen
    # RLDS: episode_metadata/success 1 / 0 / -1, the last reward 1 / 0 / NaN; democli's reader gives None back.
    r = export(work, to="rlds", out=tmp_path / "rlds", run=RUN)
    assert any(e["field"] == "steps/reward" and "NaN" in e["reason"] for e in r.not_carried)
    assert any(e["field"] == "success" and "unknown for 1 of" in e["reason"] for e in r.not_carried)
    inp = open_input(_readable(tmp_path / "rlds", "rlds"))
    emap = _map(tmp_path / "rlds")
    for ref in inp.refs:
        eid = next(k for k, v in emap.items() if v["locator"] == ref.locator)
        with inp.open(ref) as ep:
            assert json.loads(ep.metadata_raw)["success"] is truth[eid]
            reward = ep.read("steps/reward")
            want = np.nan if truth[eid] is None else float(truth[eid])
            assert reward[:-1].tolist() == [0.0] * (len(reward) - 1)
            assert np.array_equal(reward[-1:], [want], equal_nan=True)
    report = json.loads((tmp_path / "rlds" / "reports" / "export.json").read_text())
    assert report["not_carried"] == r.not_carried and report["verified"] is None
    # robomimic: @success only where known; LeRobot: a nullable per-episode success column.
    export(work, to="robomimic", out=tmp_path / "rm", run=RUN)
    with h5py.File(tmp_path / "rm" / "dataset.hdf5", "r") as f:
        for eid, place in _map(tmp_path / "rm").items():
            g = f["data"][place["demo"]]
            assert (bool(g.attrs["success"]) if "success" in g.attrs else None) is truth[eid]
    export(work, to="lerobot", out=tmp_path / "lr", run=RUN)
    rows = pq.read_table(tmp_path / "lr" / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    by_index = {v["index"]: k for k, v in _map(tmp_path / "lr").items()}
    assert {by_index[row["episode_index"]]: row["success"] for row in rows} == truth
    # ... and the other metadata the source holds, as text columns lerobot loads with the episodes.
    assert {by_index[row["episode_index"]]: row["metadata/operator_id"] for row in rows} == {
        eid: str(src.frames(eid).metadata["operator_id"]) for eid in truth
    }


def test_verify_names_consumer_version_and_checks(version, tmp_path):
    import h5py

    r = export(version, to="act", out=tmp_path / "act", verify=True, run=RUN)
    report = json.loads((tmp_path / "act" / "reports" / "export.json").read_text())
    v = report["verified"]
    assert v == r.verify and v["status"] == "layout-checked" and v["version"] == h5py.__version__
    assert v["consumer"].startswith("ACT") and v["checks"] and v["episodes"] == len(_splits(version))
    assert json.loads((tmp_path / "act" / "export.json").read_text())["verified"] == v
    # ACT holds no metadata and no task text: the export says so, field by field.
    fields = {e["field"] for e in r.not_carried}
    assert {"task text", "robot_type", "metadata.operator_id", "metadata.task_variant"} <= fields
    assert "dimension names" not in fields  # no key declares names: <key>.<index> is all there was


def test_dimension_names_are_the_sources():
    from democli.contract import parse_contract
    from democli.exporters.vectors import layout_of

    from conftest import CONTRACT

    text = CONTRACT.read_text().replace(
        "joint_positions: {shape: [7], dtype: float32,",
        "joint_positions: {shape: [7], dtype: float32, names: [j1, j2, j3, j4, j5, j6, x],",
    )
    text = text.replace("gripper:  {shape: [1], dtype: float32,", "gripper:  {shape: [1], dtype: float32, names: [x],")
    assert "names: [j1" in text and "names: [x]" in text
    lay = layout_of(parse_contract(text))
    # Names as the contract (and so the source) has them; the key only where two keys of a vector share one.
    assert lay.state_names[:7] == ["j1", "j2", "j3", "j4", "j5", "j6", "x"]
    assert lay.state_names[7:9] == ["ee_pose.0", "ee_pose.1"]
    assert lay.action_names[-1] == "x"


@pytest.fixture(scope="module")
def reachy(tmp_path_factory) -> Path:
    return _real_version(tmp_path_factory.mktemp("reachy"), "lerobot/reachy2_apple_storage_v30")


def _real_version(tmp_path: Path, sample: str) -> Path:
    """A real sample validated with its inferred draft into a first version."""
    from conftest import shared_data
    from democli.infer import infer_contract
    from democli.pipeline.validate import validate

    path = shared_data(sample)
    draft = tmp_path / "draft.yaml"
    draft.write_text(infer_contract(path).text)
    validate(path, contract=draft, out=tmp_path / "v1", run=RUN)
    return tmp_path / "v1"


def test_real_lerobot_sample_keeps_robot_names_and_says_what_it_drops(tmp_path):
    from conftest import shared_data

    src = json.loads((shared_data("lerobot/unitree_g1_inspire_v21") / "meta" / "info.json").read_text())
    v1 = _real_version(tmp_path, "lerobot/unitree_g1_inspire_v21")
    r = export(v1, to="lerobot", out=tmp_path / "lr", run=RUN)
    info = json.loads((tmp_path / "lr" / "meta" / "info.json").read_text())
    # The draft says platform: unknown; the source's robot_type is carried instead.
    assert info["robot_type"] == src["robot_type"] == "Unitree_G1_Inspire"
    want = [
        n
        for group in src["features"]["observation.state"]["names"]
        for n in (group if isinstance(group, list) else [group])
    ]
    assert info["features"]["observation.state"]["names"] == want and want[0] == "kLeftShoulderPitch"
    assert len(info["features"]["action"]["names"]) == 26 and not any(
        n.startswith(("state.", "action.")) for n in info["features"]["action"]["names"]
    )
    # The declared camera has no video files here: named, with why, in the report and on the result.
    report = json.loads((tmp_path / "lr" / "reports" / "export.json").read_text())
    assert report["not_carried"] == r.not_carried
    assert [e["field"] for e in r.not_carried if "camera" in e["reason"]] == ["observation.images.cam_high"]


@pytest.mark.parametrize("to", ["lerobot", "rlds", "robomimic", "act"])
def test_real_sample_round_trip_adds_no_finding(reachy, tmp_path, to):
    from democli.formats import open_input

    before = _codes(json.loads((reachy / "reports" / "validate.json").read_text()))
    after, out, draft = _round_trip(reachy, to, tmp_path)
    assert "control_hz: 30" in draft  # the rate travels (at 10 Hz the idle tails become T107)
    assert after <= before, sorted(after - before)
    if to == "rlds":  # the rate is in metadata.json, where democli's reader (and infer) take it from
        root = _readable(out, to)
        assert json.loads((root / "metadata.json").read_text())["control_hz"] == 30.0
        assert open_input(root).facts["fps"] == 30.0


def test_robomimic_export_keeps_the_sources_demos_env_and_states(tmp_path):
    import h5py

    from democli.infer import infer_contract
    from democli.pipeline.validate import validate
    from democli.synth import make_episode

    from reader_samples import robomimic_file

    episodes = [make_episode(3, i)[0] for i in range(3)]
    path = robomimic_file(tmp_path / "demos.hdf5", episodes, first=4)  # demo_4, demo_5, demo_6
    env_args = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {"robots": ["Panda"], "control_freq": 10}})
    with h5py.File(path, "r+") as f:
        f["data"].attrs["env_args"] = env_args
        f["data"].attrs["repository_version"] = "1.4.1"
        for i, name in enumerate(sorted(f["data"])):
            g = f["data"][name]
            n = g.attrs["num_samples"]
            g.create_dataset("states", data=np.arange(n * 5, dtype=np.float64).reshape(n, 5) + i)
            g.create_group("initial_state").create_dataset("joint_pos", data=np.full(7, float(i)))
            g.attrs["model_file"] = f"<mujoco model {i}/>"
    draft = tmp_path / "c.yaml"
    draft.write_text(infer_contract(path).text)
    validate(path, contract=draft, out=tmp_path / "v1", run=RUN)
    r = export(tmp_path / "v1", to="robomimic", out=tmp_path / "rm", run=RUN)
    with h5py.File(path, "r") as src, h5py.File(tmp_path / "rm" / "dataset.hdf5", "r") as f:
        assert sorted(f["data"]) == ["demo_4", "demo_5", "demo_6"]  # the source's ids, not renumbered
        assert f["data"].attrs["env_args"] == env_args and f["data"].attrs["repository_version"] == "1.4.1"
        for name in ("demo_4", "demo_5", "demo_6"):
            g, s = f["data"][name], src["data"][name]
            assert np.array_equal(g["states"][()], s["states"][()])
            assert np.array_equal(g["initial_state/joint_pos"][()], s["initial_state/joint_pos"][()])
            assert g.attrs["model_file"] == s.attrs["model_file"]
            assert np.array_equal(g["actions"][()], s["actions"][()].astype(np.float32))
            assert "success" not in g.attrs  # no label in the source: unknown, not False
    assert {place["demo"] for place in r.episode_map.values()} == {"demo_4", "demo_5", "demo_6"}
    assert any(e["field"] == "rewards" for e in r.not_carried)


def test_a_declared_camera_is_named_only_when_the_export_leaves_it_out(tmp_path):
    # Dobot CR5 (real, its AV1 videos present): the draft exports the camera, so nothing is said;
    # a contract without it gets the camera named as not carried.
    import re
    from types import SimpleNamespace

    from conftest import shared_data
    from democli.contract import parse_contract
    from democli.exporters.source import source_facts
    from democli.exporters.vectors import layout_of
    from democli.formats import open_input
    from democli.infer import infer_contract
    from democli.pipeline.export import common_drops

    path = shared_data("lerobot/dobot_cr5_v21")
    inp = open_input(path)
    facts = source_facts(inp.root, inp.refs)
    assert facts.robot_type == "cr5" and facts.cameras == ("observation.images.top",)
    text = infer_contract(path).text
    without = re.sub(r"\ncameras:\n  top:[^\n]*|\n  images\.top: \{shape[^\n]*", "", text)
    assert "images.top" in text and "images.top" not in without
    for draft, named in ((text, []), (without, ["observation.images.top"])):
        c = parse_contract(draft)
        job = SimpleNamespace(layout=layout_of(c), contract=c, extra={"robot_type": "cr5"}, episodes=[], root=inp.root)
        assert [e["field"] for e in common_drops(job, facts)] == named


def test_real_rlds_sample_round_trips(tmp_path):
    # BridgeData (real RLDS, no rate stored, no success labels) exported as RLDS: what validate found
    # in the source is all the round trip may find; the instruction travels, unknown success stays unknown.
    from democli.formats import open_input

    v1 = _real_version(tmp_path, "rlds/bridge_debug")
    before = _codes(json.loads((v1 / "reports" / "validate.json").read_text()))
    after, _out, _draft = _round_trip(v1, "rlds", tmp_path)
    assert after <= before, sorted(after - before)
    inp = open_input(_readable(tmp_path / "x-rlds", "rlds"))
    with inp.open(inp.refs[0]) as ep:
        meta = json.loads(ep.metadata_raw)
    assert meta["language_instruction"] and meta["success"] is None  # unknown stays unknown
