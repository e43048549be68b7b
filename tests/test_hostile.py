"""Hostile and malformed inputs: a clear finding or error, never a traceback, never a read outside IN."""

from __future__ import annotations

import json
import os
import shutil

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from democli.cli.app import app
from democli.pipeline import RunOptions
from democli.pipeline.validate import validate

from conftest import CONTRACT, copy_tree


def run_opts(**kw):
    return RunOptions(**{"workers": 1, "cache_dir": None, **kw})


def one_episode(tmp_path, clean_sample, name="episode_000000.h5"):
    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(clean_sample / "contract.yaml", data)
    shutil.copy(clean_sample / "episode_000000.h5", data / name)
    return data, data / name


def codes(report):
    return [(f["code"], f["key"]) for f in report["findings"]]


def test_virtual_dataset_sourced_from_another_file_is_not_read(tmp_path, clean_sample):
    data, episode = one_episode(tmp_path, clean_sample)
    secret = tmp_path / "secret.h5"
    with h5py.File(episode, "r") as f:
        q = f["observations/joint_positions"][()]
    with h5py.File(secret, "w") as f:
        f["q"] = q
    layout = h5py.VirtualLayout(shape=q.shape, dtype=q.dtype)
    layout[:] = h5py.VirtualSource(str(secret), "q", shape=q.shape)
    with h5py.File(episode, "r+") as f:
        del f["observations/joint_positions"]
        f["observations"].create_virtual_dataset("joint_positions", layout)
    report = validate(data, run=run_opts()).report
    assert codes(report) == [("F103", "observations/joint_positions")]
    assert "virtual dataset with a source in another file" in report["findings"][0]["message"]


def test_external_raw_storage_is_not_read(tmp_path, clean_sample):
    data, episode = one_episode(tmp_path, clean_sample)
    raw = tmp_path / "outside.bin"
    raw.write_bytes(np.zeros((10, 3), np.float32).tobytes())
    with h5py.File(episode, "r+") as f:
        f["observations"].create_dataset(
            "extra_sensor", shape=(10, 3), dtype="f4", external=[(str(raw), 0, h5py.h5f.UNLIMITED)]
        )
    report = validate(data, run=run_opts()).report
    assert codes(report) == [("F103", "observations/extra_sensor")]


def test_soft_link_to_missing_object_is_not_a_crash(tmp_path, clean_sample):
    data, episode = one_episode(tmp_path, clean_sample)
    with h5py.File(episode, "r+") as f:
        f["observations/extra_sensor"] = h5py.SoftLink("/nowhere/at/all")
    assert validate(data, run=run_opts()).report["findings"] == []


def test_metadata_nested_deeply_is_a_finding(tmp_path, clean_sample):
    data, episode = one_episode(tmp_path, clean_sample)
    with h5py.File(episode, "r+") as f:
        f.attrs["metadata"] = "[" * 100_000 + "]" * 100_000
    report = validate(data, run=run_opts()).report
    assert codes(report) == [("M101", "metadata")]
    assert "nested too deeply" in report["findings"][0]["message"]


@pytest.mark.parametrize("name", ["episode with spaces.h5", "épisode_ü.h5", "-leading-dash.h5"])
def test_awkward_file_names(tmp_path, clean_sample, name):
    data, _ = one_episode(tmp_path, clean_sample, name)
    out = tmp_path / "v1"
    result = validate(data, out=out, run=run_opts())
    stem = name[:-3]
    assert result.report["findings"] == []
    manifest = json.loads((out / "dataset.json").read_text())
    assert [e["id"] for e in manifest["episodes"]] == [stem]
    assert (out / "episodes" / f"{stem}.h5").is_file()


def test_not_hdf5_at_all_is_unreadable(tmp_path, clean_sample):
    data, episode = one_episode(tmp_path, clean_sample)
    episode.write_bytes(b"this is a text file pretending to be an episode\n" * 50)
    assert codes(validate(data, run=run_opts()).report) == [("F101", None)]


def test_manifest_with_escaping_paths_is_refused(tmp_path, clean_sample):
    out = tmp_path / "v1"
    validate(clean_sample, out=out, run=run_opts(workers=2))
    manifest = json.loads((out / "dataset.json").read_text())
    for bad in ("../../etc/passwd", "/etc/passwd", "episodes/a\x00b.h5"):
        manifest["episodes"][0]["source"]["path"] = bad
        (out / "dataset.json").write_text(json.dumps(manifest))
        r = CliRunner().invoke(app, ["validate", str(out)])
        assert r.exit_code == 2, bad
        assert r.output.startswith(f"Error: {out / 'dataset.json'}: unsafe path"), r.output


def test_duplicate_ids_are_an_error(tmp_path, clean_sample):
    data = copy_tree(clean_sample, tmp_path / "data")
    shutil.copy(data / "episode_000001.h5", data / "episode_000001.hdf5")
    r = CliRunner().invoke(app, ["validate", str(data)])
    assert r.exit_code == 2
    assert r.output == (
        "Error: two episode files give the id 'episode_000001': episode_000001.h5 and "
        "episode_000001.hdf5\n  rename one of them; ids must be unique\n"
    )


def test_timeout_becomes_a_finding_and_the_run_goes_on(tmp_path, clean_sample):
    data, episode = one_episode(tmp_path, clean_sample)
    shutil.copy(clean_sample / "episode_000001.h5", data)
    # A tiny limit: every episode overruns, each becomes F106, and validate still finishes.
    report = validate(data, run=run_opts(timeout_s=0.001)).report
    assert [f["code"] for f in report["findings"]] == ["F106", "F106"]
    assert "exceeded" in report["findings"][0]["message"]


# -- symbolic links out of a version, on every stage that reads episodes -----------------------

SPLIT_ARGS = ["--group-by", "", "--ratios", "train=0.5,val=0.25,test=0.25"]
READING_STAGES = {
    "clean": ["clean"],
    "filter": ["filter"],
    "split": ["split", *SPLIT_ARGS],
    "normalize": ["normalize"],
    "dedup": ["dedup"],
    "export": ["export", "--to", "lerobot"],
}


@pytest.fixture
def split_version(tmp_path, clean_sample):
    raw = tmp_path / "raw"
    raw.mkdir()
    shutil.copy(clean_sample / "contract.yaml", raw)
    for i in range(4):
        shutil.copy(clean_sample / f"episode_{i:06d}.h5", raw)
    assert CliRunner().invoke(app, ["validate", str(raw), "-o", str(tmp_path / "v1"), "-j", "0"]).exit_code == 0
    r = CliRunner().invoke(app, ["split", str(tmp_path / "v1"), *SPLIT_ARGS, "-o", str(tmp_path / "v2"), "-j", "0"])
    assert r.exit_code == 0, r.output
    return tmp_path / "v2"


def link_out(version, target_of):
    """Replace episode_000001 of the version by a symlink to a copy of ``target_of`` outside it."""
    outside = version.parent / "outside.h5"
    shutil.copy(version / "episodes" / f"{target_of}.h5", outside)
    link = version / "episodes" / "episode_000001.h5"
    link.unlink()
    link.symlink_to(os.path.relpath(outside, link.parent))
    return outside


def stage_run(stage, version, *extra):
    argv = READING_STAGES[stage]
    return CliRunner().invoke(app, [argv[0], str(version), *argv[1:], "-j", "0", "--report-format", "json", *extra])


@pytest.mark.parametrize("stage", sorted(READING_STAGES))
def test_a_symlink_out_of_the_version_is_not_read(split_version, stage):
    link_out(split_version, "episode_000002")  # another episode's bytes: not what the manifest records
    r = stage_run(stage, split_version)
    if stage == "export":
        r = stage_run(stage, split_version, "-o", str(split_version.parent / "out"))
        assert r.exit_code == 2
        assert "episode_000001.h5 is a symbolic link to a file outside" in r.output
        assert "--follow-symlinks" in r.output
        return
    refused = [
        f
        for f in json.loads(r.stdout)["findings"]
        if f["episode"] == "episode_000001" and "symbolic link" in f["message"]
    ]
    assert r.exit_code == 1
    assert [(f["code"], f["severity"]) for f in refused] == [("F106", "error")]
    assert "--follow-symlinks" in refused[0]["message"]
    out = split_version.parent / "out"
    r = stage_run(stage, split_version, "-o", str(out))
    if stage == "clean":  # clean drops what it cannot read
        assert r.exit_code == 0
        removed = json.loads((out / "removed.json").read_text())["removed"]
        assert [x["episode"] for x in removed] == ["episode_000001"]
    else:  # the others keep such an episode, so they refuse to link it into OUT
        assert r.exit_code == 2
        assert "is a symbolic link to a file outside the input; it is not linked into" in r.output
        assert not out.exists()


@pytest.mark.parametrize("stage", sorted(READING_STAGES))
def test_follow_symlinks_reads_it(split_version, stage):
    link_out(split_version, "episode_000002")
    out = split_version.parent / "out"
    r = stage_run(stage, split_version, "--follow-symlinks", "-o", str(out))
    assert r.exit_code == 0, r.output
    assert "symbolic link" not in r.output
    assert "symbolic link" not in (out / "reports" / f"{stage}.json").read_text()


@pytest.mark.parametrize("stage", ["clean", "filter", "normalize"])
def test_a_link_whose_content_the_manifest_vouches_for_is_read(split_version, stage):
    """democli links a version's files to its parent's where hard links are impossible; a link to
    exactly the bytes the manifest records reveals nothing and is read without the flag."""
    link_out(split_version, "episode_000001")
    out = split_version.parent / "out"
    r = stage_run(stage, split_version, "-o", str(out))
    assert r.exit_code == 0, r.output
    assert "symbolic link" not in r.output
    assert "episode_000001" in [e["id"] for e in json.loads((out / "dataset.json").read_text())["episodes"]]


# -- symbolic links out of a raw folder: reported (F108), not silently left out ---------------

RAW_LINK_MESSAGE = (
    "episode_000004.h5 is a symbolic link to a file outside {raw}; not followed (pass --follow-symlinks to follow it)"
)


@pytest.fixture
def raw_with_link(tmp_path, clean_sample):
    """Four episodes, and episode_000004.h5 a link to a copy of episode_000002 outside the folder."""
    raw = tmp_path / "raw"
    raw.mkdir()
    shutil.copy(clean_sample / "contract.yaml", raw)
    for i in range(4):
        shutil.copy(clean_sample / f"episode_{i:06d}.h5", raw)
    outside = tmp_path / "store" / "episode_000004.h5"
    outside.parent.mkdir()
    shutil.copy(clean_sample / "episode_000002.h5", outside)
    (raw / "episode_000004.h5").symlink_to(os.path.relpath(outside, raw))
    return raw


def raw_run(stage, raw, *extra):
    # A raw folder has no splits.json: normalize is asked for statistics over every episode.
    argv = READING_STAGES[stage] + (["--all-episodes"] if stage == "normalize" else [])
    r = CliRunner().invoke(app, [argv[0], str(raw), *argv[1:], "-j", "0", "--report-format", "json", *extra])
    assert r.exit_code in (0, 1), r.output
    return r, json.loads(r.stdout)


@pytest.mark.parametrize("stage", ["clean", "dedup", "filter", "split", "normalize"])
def test_a_raw_folders_link_out_is_reported(raw_with_link, stage):
    r, report = raw_run(stage, raw_with_link)
    links = [f for f in report["findings"] if f["code"] == "F108"]
    assert links == [
        {
            "code": "F108",
            "severity": "error",
            "episode": "episode_000004",
            "key": None,
            "frames": None,
            "message": RAW_LINK_MESSAGE.format(raw=raw_with_link),
        }
    ]
    assert r.exit_code == 1  # an error finding fails a report-only run
    assert report["episodes"]["checked"] == 5 and report["episodes"]["with_errors"] >= 1
    if stage == "dedup":  # not read, so its duplicate of episode_000002 is not seen
        assert [f["code"] for f in report["findings"]] == ["F108"]
    if stage == "split":
        assert sum(report["split"]["counts"].values()) == 4


@pytest.mark.parametrize("stage", ["clean", "dedup", "filter", "split", "normalize"])
def test_a_raw_folders_link_out_is_read_with_follow_symlinks(raw_with_link, stage):
    r, report = raw_run(stage, raw_with_link, "--follow-symlinks")
    assert "symbolic link" not in r.output
    assert report["episodes"]["checked"] == 5
    if stage == "dedup":  # read: it is an exact duplicate of episode_000002
        assert [(p["code"], p["episode"], p["twin"]) for p in report["dedup"]["pairs"]] == [
            ("Q301", "episode_000004", "episode_000002")
        ]
    if stage == "split":
        assert sum(report["split"]["counts"].values()) == 5
    if stage == "filter":
        assert report["filter"]["kept"] + sum(report["filter"]["removed"].values()) == 5
    if stage == "normalize":  # the statistics are over all five episodes
        assert report["normalize"]["episodes"] == "all"


def test_a_contract_can_turn_f108_off_on_every_stage(raw_with_link):
    contract = raw_with_link / "contract.yaml"
    text = contract.read_text()
    assert "\nrules: {}" in text
    contract.write_text(text.replace("\nrules: {}", "\nrules: {F108: off}"))
    for stage in ("clean", "filter", "split", "dedup", "normalize"):
        _, report = raw_run(stage, raw_with_link)
        assert "F108" not in [f["code"] for f in report["findings"]], stage
        assert report["episodes"]["checked"] == 5, stage  # turned off, still counted, still not read


def test_an_export_of_a_raw_folder_reports_the_link_it_left_out(raw_with_link):
    out = raw_with_link.parent / "out"
    r = CliRunner().invoke(app, ["export", str(raw_with_link), "--to", "lerobot", "-o", str(out), "-j", "0"])
    assert r.exit_code == 0, r.output
    report = json.loads((out / "reports" / "export.json").read_text())
    assert [(f["code"], f["episode"], f["message"]) for f in report["findings"]] == [
        ("F108", "episode_000004", RAW_LINK_MESSAGE.format(raw="the input folder"))
    ]
    assert report["export"]["episodes"] == 4
    r = CliRunner().invoke(
        app,
        ["export", str(raw_with_link), "--to", "lerobot", "-o", str(out), "-j", "0", "--force", "--follow-symlinks"],
    )
    assert r.exit_code == 0, r.output
    report = json.loads((out / "reports" / "export.json").read_text())
    assert report["findings"] == [] and report["export"]["episodes"] == 5


def test_dedup_reports_an_episode_it_cannot_read(raw_with_link):
    (raw_with_link / "episode_000001.h5").write_bytes(b"not an HDF5 file\n" * 64)
    _, report = raw_run("dedup", raw_with_link, "--follow-symlinks")
    unread = [f for f in report["findings"] if f["code"] == "F106"]
    assert [(f["episode"], f["severity"]) for f in unread] == [("episode_000001", "error")]
    assert unread[0]["message"].startswith("reading the episode failed: ")
    assert unread[0]["message"].endswith("; not compared for duplicates")
    assert report["episodes"]["with_errors"] == 1 and report["skipped"] == ["episode_000001"]


def test_dedup_reports_what_it_cannot_read_in_the_against_dataset(tmp_path, raw_with_link, clean_sample):
    against = tmp_path / "against"
    against.mkdir()
    shutil.copy(clean_sample / "contract.yaml", against)
    shutil.copy(clean_sample / "episode_000010.h5", against)
    (against / "episode_000011.h5").write_bytes(b"not an HDF5 file\n" * 64)
    (against / "episode_000012.h5").symlink_to(os.path.relpath(tmp_path / "store" / "episode_000004.h5", against))
    _, report = raw_run("dedup", raw_with_link, "--against", str(against))
    # No episode for the --against dataset's: its ids are not IN's.
    assert [(f["code"], f["episode"]) for f in report["findings"]] == [
        ("F106", None),
        ("F108", None),
        ("F108", "episode_000004"),
    ]
    assert report["findings"][0]["message"].startswith("--against against: reading episode episode_000011 failed")
    assert report["findings"][1]["message"] == (
        "episode_000012.h5 is a symbolic link to a file outside the "
        "--against folder against; not followed (pass --follow-symlinks "
        "to follow it)"
    )
    assert report["episodes"]["with_errors"] == 1


# -- chunk shapes that make reading one frame decompress gigabytes ------------------------------


def add_chunk_bomb(episode, rows=2048):
    """A dataset of ``frames`` x rows x 1024 bytes stored as ONE gzip chunk of zeros: a few hundred
    KB on disk, but reading any frame would decompress the whole chunk (over 256 MiB)."""
    import zlib

    with h5py.File(episode, "r+") as f:
        frames = f["timestamps"].shape[0]
        shape = (frames, rows, 1024)
        dset = f["observations"].create_dataset(
            "depth_front", shape=shape, dtype="u1", chunks=shape, compression="gzip"
        )
        packer = zlib.compressobj(1)
        block = bytes(rows * 1024)
        data = b"".join(packer.compress(block) for _ in range(frames)) + packer.flush()
        dset.id.write_direct_chunk((0, 0, 0), data)
    return frames * rows * 1024


def test_a_chunk_bomb_is_refused_from_its_declared_shape(tmp_path, clean_sample):
    import time

    from democli.formats import open_episode, open_input
    from democli.formats.canonical import MAX_CHUNK_BYTES

    data, episode = one_episode(tmp_path, clean_sample)
    assert add_chunk_bomb(episode) > MAX_CHUNK_BYTES
    assert episode.stat().st_size < 8 << 20
    inp = open_input(data)
    with open_episode(inp.root, inp.refs[0]) as ep:
        assert "observations/depth_front" not in ep.arrays
        assert ep.blocked["observations/depth_front"].reason == "chunk"
        assert "MiB each (limit 256 MiB); not read" in ep.blocked["observations/depth_front"].message
    # Under a worker memory limit far below the chunk: had it been read, this would be F106.
    start = time.monotonic()
    report = validate(data, run=run_opts(max_memory_mb=1024)).report
    assert time.monotonic() - start < 30
    assert "F106" not in [c for c, _ in codes(report)]


def test_a_chunk_under_the_bound_is_read(tmp_path, clean_sample):
    from democli.formats import open_episode, open_input

    data, episode = one_episode(tmp_path, clean_sample)
    add_chunk_bomb(episode, rows=8)
    inp = open_input(data)
    with open_episode(inp.root, inp.refs[0]) as ep:
        assert "observations/depth_front" in ep.arrays
        assert not ep.read("observations/depth_front").any()


def test_a_chunk_bomb_is_an_f_finding(tmp_path, clean_sample):
    import time

    data, episode = one_episode(tmp_path, clean_sample)
    add_chunk_bomb(episode)
    start = time.monotonic()
    report = validate(data, run=run_opts(max_memory_mb=1024)).report
    assert time.monotonic() - start < 30
    # Reported once, by F109 alone: not as a crash (F106), a read error (F105) or a missing key.
    assert codes(report) == [("F109", "observations/depth_front")]
    message = report["findings"][0]["message"]
    assert message.startswith("observations/depth_front: compressed chunks of shape (")
    assert "MiB each (limit 256 MiB)" in message and "h5repack -l observations/depth_front:CHUNK=" in message


# -- special files: only regular files are read (docs/security.md, "Special files") -----------

HANG_GUARD_S = 300  # a hang guard only: a run that finishes at all proves nothing blocked on the FIFO


def democli(*argv, cwd=None, env=None):
    """democli in its own process, so a regression that blocks on a FIFO fails the test instead
    of hanging the suite."""
    import subprocess
    import sys
    from pathlib import Path

    import democli as pkg

    src = str(Path(pkg.__file__).resolve().parents[1])
    env = {**os.environ, **(env or {}), "PYTHONPATH": src + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run(
        [sys.executable, "-m", "democli", *map(str, argv)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=HANG_GUARD_S,
        check=False,
    )


def three_episodes(tmp_path, clean_sample):
    raw = tmp_path / "raw"
    raw.mkdir()
    shutil.copy(clean_sample / "contract.yaml", raw)
    for i in range(3):
        shutil.copy(clean_sample / f"episode_{i:06d}.h5", raw)
    return raw


@pytest.mark.parametrize("kind", ["fifo", "dev-zero", "link-to-fifo"])
def test_a_special_file_as_contract_is_refused_at_once(tmp_path, clean_sample, kind):
    raw = three_episodes(tmp_path, clean_sample)
    target = tmp_path / "contract.yaml"
    if kind == "dev-zero":
        target = "/dev/zero"
    else:
        fifo = tmp_path / "pipe"
        os.mkfifo(fifo)
        if kind == "fifo":
            target = fifo
        else:
            target.symlink_to(fifo)
    r = democli("validate", raw, "--contract", target, "-j", "0", "--no-cache")
    what = {
        "fifo": "a FIFO (named pipe)",
        "dev-zero": "a character device",
        "link-to-fifo": "a link to a FIFO (named pipe)",
    }[kind]
    assert (r.returncode, r.stdout) == (2, "")
    assert r.stderr == (
        f"Error: {target}: {what}, not a regular file; democli reads only regular files\n"
        "  replace it with the file itself\n"
    )


def test_a_contract_over_the_limit_is_refused_from_the_bytes_read(tmp_path, monkeypatch):
    from democli import safepath
    from democli.contract import MAX_CONTRACT_BYTES, load_contract
    from democli.errors import ContractError

    big = tmp_path / "big.yaml"
    big.write_bytes(b"#" * (3 * MAX_CONTRACT_BYTES))
    read = []
    real_read = os.read
    monkeypatch.setattr(safepath.os, "read", lambda fd, n: read.append(real_read(fd, n)) or read[-1])
    with pytest.raises(ContractError) as exc:
        load_contract(big)
    assert str(exc.value) == f"{big}: over {MAX_CONTRACT_BYTES} bytes; a contract is at most {MAX_CONTRACT_BYTES}"
    assert sum(map(len, read)) == MAX_CONTRACT_BYTES + 1


def test_read_regular_never_trusts_stat_for_the_size(tmp_path, monkeypatch):
    from democli import safepath

    f = tmp_path / "f"
    f.write_bytes(b"x" * 101)
    real_fstat = os.fstat

    class Lying:  # a stat result claiming 0 bytes, as /proc and /dev files do
        def __init__(self, st):
            self._st = st

        def __getattr__(self, name):
            return 0 if name == "st_size" else getattr(self._st, name)

    monkeypatch.setattr(safepath.os, "fstat", lambda fd: Lying(real_fstat(fd)))
    monkeypatch.setattr(safepath.os, "lstat", lambda p: Lying(os.stat(p, follow_symlinks=False)))
    assert safepath.read_regular(f, 101) == b"x" * 101
    with pytest.raises(safepath.FileTooLarge, match="over 100 bytes"):
        safepath.read_regular(f, 100)


def findings_of(r):
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    return [(f["code"], f["episode"], f["message"]) for f in json.loads(r.stdout)["findings"]]


@pytest.mark.parametrize("cache", ["--no-cache", "cached"])
def test_a_fifo_named_like_an_episode_is_f101_not_a_hang(tmp_path, clean_sample, cache):
    """Also with the result cache on, whose key hashes each episode file before it is opened."""
    raw = three_episodes(tmp_path, clean_sample)
    os.mkfifo(raw / "episode_000003.h5")
    flags = ["--no-cache"] if cache == "--no-cache" else []
    env = {"XDG_CACHE_HOME": str(tmp_path / "cache")}
    r = democli("validate", raw, "-j", "1", *flags, "--report-format", "json", env=env)
    message = (
        f"cannot open episode_000003.h5: {raw}/episode_000003.h5: a FIFO (named pipe), not a regular "
        "file; democli reads only regular files"
    )
    assert findings_of(r) == [("F101", "episode_000003", message)]
    assert json.loads(r.stdout)["episodes"]["checked"] == 4


@pytest.mark.parametrize("fmt", ["robomimic", "aloha"])
def test_a_fifo_beside_other_layouts_is_f101(tmp_path, fmt):
    from reader_samples import aloha_file, robomimic_file

    from democli.synth import make_episode

    raw = tmp_path / "raw"
    raw.mkdir()
    episodes = [make_episode(3, i)[0] for i in range(2)]
    if fmt == "robomimic":
        robomimic_file(raw / "demos.hdf5", episodes)
    else:
        aloha_file(raw / "episode_0.hdf5", episodes[0])
    os.mkfifo(raw / "zz_pipe.hdf5")
    r = democli("validate", raw, "-j", "1", "--no-cache", "--report-format", "json", "--contract", CONTRACT)
    assert "Traceback" not in r.stderr and r.returncode in (1, 2), r.stderr
    report = json.loads(r.stdout)
    fifo = [(f["code"], f["message"]) for f in report["findings"] if f["episode"] == "zz_pipe"]
    message = (
        f"cannot open zz_pipe.hdf5: {raw}/zz_pipe.hdf5: a FIFO (named pipe), not a regular file; "
        "democli reads only regular files"
    )
    assert fifo == [("F101", message)]


def test_follow_symlinks_onto_dev_zero_is_f101_not_a_hang(tmp_path, clean_sample):
    raw = three_episodes(tmp_path, clean_sample)
    (raw / "episode_000003.h5").symlink_to("/dev/zero")
    r = democli("validate", raw, "-j", "1", "--no-cache", "--follow-symlinks", "--report-format", "json")
    message = (
        f"cannot open episode_000003.h5: {raw}/episode_000003.h5: a link to a character device, not a "
        "regular file; democli reads only regular files"
    )
    assert findings_of(r) == [("F101", "episode_000003", message)]


# -- contracts that exhaust the parser: a ContractError naming the file --------------------------


@pytest.mark.parametrize(
    "body,message",
    [
        ("a: " + "[" * 50_000 + "]" * 50_000, "nested too deeply; a contract is a few levels of mappings and lists"),
        ("{a: " * 50_000 + "}" * 50_000, "nested too deeply; a contract is a few levels of mappings and lists"),
        ("control_hz: " + "9" * 5001, "1: control_hz: a number of 5001 digits; a contract's numbers are short"),
    ],
)
def test_a_contract_that_exhausts_the_parser_is_exit_2(tmp_path, clean_sample, body, message):
    raw = three_episodes(tmp_path, clean_sample)
    bad = tmp_path / "bad.yaml"
    bad.write_text(body)
    r = CliRunner().invoke(app, ["validate", str(raw), "--contract", str(bad), "-j", "0", "--no-cache"])
    assert r.exit_code == 2
    sep = ":" if message[0].isdigit() else ": "
    assert r.output == f"Error: {bad}{sep}{message}\n"


# -- directory links never take over detection or listing (docs/security.md) ------------------


def tree_hash(folder):
    """sha256 of every path, kind and content below folder (links not followed)."""
    import hashlib

    h = hashlib.sha256()
    for dirpath, dirnames, filenames in sorted(os.walk(folder)):
        dirnames.sort()
        for name in sorted(dirnames + filenames):
            p = os.path.join(dirpath, name)
            h.update(os.path.relpath(p, folder).encode() + b"\0")
            if os.path.islink(p):
                h.update(b"L" + os.readlink(p).encode())
            elif os.path.isfile(p):
                with open(p, "rb") as fh:
                    h.update(b"F" + fh.read())
    return h.hexdigest()


def test_a_directory_link_to_an_rlds_folder_does_not_take_over_detection(tmp_path, clean_sample):
    from democli.formats import open_input
    from reader_samples import rlds_folder

    raw = three_episodes(tmp_path, clean_sample)
    elsewhere, _truth = rlds_folder(tmp_path / "elsewhere", {"train": 2})
    (raw / "notes").symlink_to(elsewhere, target_is_directory=True)
    before = tree_hash(tmp_path)
    inp = open_input(raw)
    assert (inp.format, [r.id for r in inp.refs]) == (
        "canonical",
        ["episode_000000", "episode_000001", "episode_000002"],
    )
    r = CliRunner().invoke(app, ["validate", str(raw), "-j", "0", "--no-cache", "--report-format", "json"])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    assert (report["episodes"]["checked"], report["findings"]) == (3, [])
    assert tree_hash(tmp_path) == before


def test_a_directory_link_one_level_down_is_not_searched_for_rlds(tmp_path, clean_sample):
    from democli.formats.detect import detect_folder
    from reader_samples import rlds_folder

    raw = three_episodes(tmp_path, clean_sample)
    elsewhere, _truth = rlds_folder(tmp_path / "elsewhere", {"train": 2})
    (raw / "sub").mkdir()
    (raw / "sub" / "notes").symlink_to(elsewhere, target_is_directory=True)
    assert detect_folder(raw) is None
    # The same RLDS folder really inside IN is found (the rule is about links out, not depth).
    shutil.copytree(elsewhere, raw / "sub" / "real")
    assert detect_folder(raw) == "rlds"


def test_a_meta_link_out_does_not_make_a_folder_lerobot(tmp_path, clean_sample):
    from democli.formats import open_input

    raw = three_episodes(tmp_path, clean_sample)
    meta = tmp_path / "elsewhere" / "meta"
    meta.mkdir(parents=True)
    (meta / "info.json").write_text(json.dumps({"codebase_version": "v2.1", "fps": 10}))
    (raw / "meta").symlink_to(meta, target_is_directory=True)
    inp = open_input(raw)
    assert (inp.format, len(inp.refs)) == ("canonical", 3)


# -- paths built from metadata: safe_join, check_component, check_template -----------------------


def test_safe_join_keeps_paths_inside_root(tmp_path):
    from democli.safepath import UnsafePath, safe_join

    root = tmp_path / "in"
    (root / "data").mkdir(parents=True)
    assert safe_join(root, "data", "chunk-000/file-000.parquet") == root / "data" / "chunk-000" / "file-000.parquet"
    assert safe_join(root, "./data/./x") == root / "data" / "x"
    (tmp_path / "outside").mkdir()
    (root / "data" / "inner").symlink_to(root / "data", target_is_directory=True)
    assert safe_join(root, "data/inner/x") == root / "data" / "inner" / "x"  # a link that stays inside
    (root / "escape").symlink_to(tmp_path / "outside", target_is_directory=True)
    refused = {
        "/etc/passwd": "an absolute path",
        "../x": "'..' leads out",
        "data/../../x": "'..' leads out",
        "a\x00b": "not a relative path",
        "": "not a relative path",
        "escape/secret": "through a symbolic link",
        "C:\\x": "an absolute path",
        "..\\x": "'..' leads out",
    }
    for part, why in refused.items():
        with pytest.raises(UnsafePath, match=why.replace("(", r"\(")):
            safe_join(root, part)
    with pytest.raises(UnsafePath, match="an absolute path"):
        safe_join(root, "data", "/abs")


def test_check_component_refuses_separators_and_dots():
    from democli.safepath import UnsafePath, check_component

    for good in ("observation.images.top", "toy", "bridge_dataset", "é"):
        assert check_component(good) == good
    for bad in ("../../x", "a/b", "a\\b", "..", ".", "", "x\x00", "x" * 256, 7, None):
        with pytest.raises(UnsafePath):
            check_component(bad)


LEROBOT_FIELDS = ("chunk_index", "file_index", "episode_chunk", "episode_index", "video_key")


@pytest.mark.parametrize(
    "template",
    [
        "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "x/{episode_index:>32}",
        "{{literal}}/{file_index}",
    ],
)
def test_check_template_accepts_what_lerobot_writes(template):
    from democli.safepath import check_template

    assert check_template(template, LEROBOT_FIELDS) == template


@pytest.mark.parametrize(
    "template,why",
    [
        ("data/{file_index:>300000000}.parquet", "at most a width of 32"),
        ("data/{file_index:033d}.parquet", "at most a width of 32"),
        ("data/{file_index:.300000000f}", "no precision"),
        ("data/{file_index:{file_index}}", "no precision"),
        ("data/{secret}.parquet", "field {secret} is not one of"),
        ("data/{file_index.__class__}", "is not one of"),
        ("data/{file_index[0]}", "is not one of"),
        ("data/{0}", "is not one of"),
        ("data/{}", "is not one of"),
        ("data/{file_index!r}", "conversion !r is not allowed"),
        ("data/{file_index", "expected '}'"),
        ("x" * 1025, "at most 1024"),
    ],
)
def test_check_template_refuses_fields_widths_and_tricks(template, why):
    from democli.safepath import UnsafePath, check_template

    with pytest.raises(UnsafePath, match=why.replace("{", r"\{").replace("}", r"\}").replace(".", r"\.")) as exc:
        check_template(template, LEROBOT_FIELDS, what="data_path")
    assert len(str(exc.value)) < 400  # the message never repeats a huge template


# -- ids read from a manifest are checked before any filesystem call (docs/security.md) --------

BAD_IDS = ["../raw/episode_000001", "../../../../tmp/planted", "/etc/passwd", "a/b", "..", "x\x00y"]


def manifest_with_id(version, bad):
    manifest = json.loads((version / "dataset.json").read_text())
    manifest["episodes"][1]["id"] = bad
    (version / "dataset.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize("bad", BAD_IDS)
def test_clean_repair_with_an_escaping_id_writes_nothing_anywhere(tmp_path, clean_sample, bad):
    raw = three_episodes(tmp_path, clean_sample)
    assert CliRunner().invoke(app, ["validate", str(raw), "-o", str(tmp_path / "v1"), "-j", "0"]).exit_code == 0
    manifest_with_id(tmp_path / "v1", bad)
    before = tree_hash(tmp_path)
    r = CliRunner().invoke(
        app,
        [
            "clean",
            str(tmp_path / "v1"),
            "-o",
            str(tmp_path / "v2"),
            "-j",
            "0",
            "--repair",
            "cast,quaternions,resample,retime,trim-idle",
        ],
    )
    assert r.exit_code == 2, r.output
    assert r.output.startswith(
        f"Error: {tmp_path / 'v1' / 'dataset.json'}: unsafe episode id {bad!r:.60}: not a plain name"
    ), r.output
    assert "Traceback" not in r.output
    assert tree_hash(tmp_path) == before
    assert not (tmp_path / "v2").exists() and not os.path.exists("/tmp/planted")


@pytest.mark.parametrize("stage", sorted(READING_STAGES))
def test_every_stage_refuses_an_escaping_id_before_reading(split_version, stage):
    manifest_with_id(split_version, "../v1/episodes/episode_000001")
    before = tree_hash(split_version.parent)
    out = split_version.parent / "out"
    r = stage_run(stage, split_version, "-o", str(out))
    assert r.exit_code == 2, r.output
    assert "unsafe episode id '../v1/episodes/episode_000001'" in r.output
    assert tree_hash(split_version.parent) == before and not out.exists()


def versions_of_every_format(tmp_path, clean_sample):
    from reader_samples import rlds_folder, robomimic_file

    from democli.synth import make_episode

    yield "canonical", three_episodes(tmp_path, clean_sample)
    robo = tmp_path / "robo"
    robo.mkdir()
    robomimic_file(robo / "demos.hdf5", [make_episode(3, i)[0] for i in range(3)])
    yield "robomimic", robo
    yield "rlds", rlds_folder(tmp_path, {"train": 3})[0]


def test_an_escaping_id_is_refused_in_a_version_of_every_format(tmp_path, clean_sample):
    for fmt, raw in versions_of_every_format(tmp_path, clean_sample):
        v = tmp_path / f"v-{fmt}"
        r = CliRunner().invoke(app, ["validate", str(raw), "-o", str(v), "-j", "0", "--contract", CONTRACT])
        assert r.exit_code in (0, 1) and v.is_dir(), (fmt, r.output)
        manifest_with_id(v, "../" + fmt)
        before = tree_hash(tmp_path)
        r = CliRunner().invoke(app, ["clean", str(v), "-o", str(tmp_path / f"c-{fmt}"), "-j", "0"])
        assert r.exit_code == 2, (fmt, r.output)
        assert f"unsafe episode id '../{fmt}'" in r.output, (fmt, r.output)
        assert tree_hash(tmp_path) == before, fmt


# -- RLDS metadata: names are plain file-name parts, fields are of their type (docs/security.md) -

RLDS_INFO_ATTACKS = {
    "absolute name": (lambda i: i.update(name="/etc/toy"), "dataset name '/etc/toy': not a plain name"),
    "escaping name": (lambda i: i.update(name="../../toy"), "dataset name '../../toy': not a plain name"),
    "escaping split": (lambda i: i["splits"][0].update(name="../train"), "splits[0].name '../train': not a plain name"),
    "shardLengths text": (
        lambda i: i["splits"][0].update(shardLengths="abc"),
        "splits[0].shardLengths must be a list of at most 100000 record counts",
    ),
    "shardLengths of text": (
        lambda i: i["splits"][0].update(shardLengths=["abc"]),
        "splits[0].shardLengths must be a list of whole record counts, not 'abc'",
    ),
    "shardLengths huge": (
        lambda i: i["splits"][0].update(shardLengths=["1"] * 100_001),
        "splits[0].shardLengths must be a list of at most 100000 record counts",
    ),
    "splits text": (lambda i: i.update(splits="train"), "splits must be a list"),
    "split not an object": (lambda i: i.update(splits=[3]), "splits[0] must be an object"),
    "name a number": (lambda i: i.update(name=5), "name must be text"),
}


@pytest.mark.parametrize("attack", sorted(RLDS_INFO_ATTACKS))
def test_hostile_rlds_dataset_info_is_exit_2_naming_the_file(tmp_path, attack):
    from reader_samples import rlds_folder

    edit, message = RLDS_INFO_ATTACKS[attack]
    folder, _ = rlds_folder(tmp_path, {"train": 2})
    outside = tmp_path / "toy-train.tfrecord-00000-of-00001"  # what an escaping name would reach
    shutil.copy(folder / "toy-train.tfrecord-00000-of-00001", outside)
    info = json.loads((folder / "dataset_info.json").read_text())
    edit(info)
    (folder / "dataset_info.json").write_text(json.dumps(info))
    before = tree_hash(tmp_path)
    r = CliRunner().invoke(app, ["validate", str(folder), "-o", str(tmp_path / "v1"), "-j", "0"])
    assert r.exit_code == 2, r.output
    assert r.output.startswith(f"Error: {folder / 'dataset_info.json'}: {message}"), r.output
    assert r.exception is None or isinstance(r.exception, SystemExit)
    assert tree_hash(tmp_path) == before and not (tmp_path / "v1").exists()


@pytest.mark.parametrize(
    "body, message",
    [
        ("[" * 100_000 + "]" * 100_000, "cannot read it: JSON nested too deeply"),
        (json.dumps({"featuresDict": 3}), "not a TFDS features description (TypeError"),
        ("\xff\xfe", "cannot read it:"),
    ],
)
def test_hostile_rlds_features_json_is_exit_2(tmp_path, body, message):
    from reader_samples import rlds_folder

    folder, _ = rlds_folder(tmp_path, {"train": 2})
    (folder / "features.json").write_bytes(body.encode("latin-1"))
    r = CliRunner().invoke(app, ["validate", str(folder), "-j", "0"])
    assert r.exit_code == 2, r.output
    assert r.output.startswith(f"Error: {folder / 'features.json'}: {message}"), r.output


def test_a_fifo_as_rlds_metadata_is_refused_at_once(tmp_path):
    from reader_samples import rlds_folder

    folder, _ = rlds_folder(tmp_path, {"train": 2})
    (folder / "features.json").unlink()
    os.mkfifo(folder / "features.json")
    r = democli("validate", folder, "-j", "0", "--no-cache")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert f"{folder / 'features.json'}: cannot read it: " in r.stderr
    assert "a FIFO (named pipe), not a regular file" in r.stderr


# -- LeRobot info.json: templates, video names, fps, depth (docs/security.md) ------------------


def lerobot_of(version, tmp_path):
    """The real v3.0 sample (repaired) or v2.1 sample, copied into tmp_path."""
    if version == "v3.0":
        from reader_samples import lerobot_clean

        return lerobot_clean(tmp_path)
    from camera_samples import dobot_copy

    return dobot_copy(tmp_path, range(2))


def set_video_key(info, new):
    key = next(k for k, v in info["features"].items() if v.get("dtype") == "video")
    info["features"][new] = info["features"].pop(key)


LEROBOT_INFO_ATTACKS = {
    "wide data_path": (
        lambda i: i.update(data_path="data/{file_index:>300000000}.parquet"),
        "data_path 'data/{file_index:>300000000}.parquet': format {file_index:>300000000} is not allowed",
    ),
    "field outside": (
        lambda i: i.update(data_path="data/{episode_index.__class__}.parquet"),
        "data_path 'data/{episode_index.__class__}.parquet': field {episode_index.__class__} is not one of",
    ),
    "wide video_path": (
        lambda i: i.update(video_path="videos/{video_key:<99}.mp4"),
        "video_path 'videos/{video_key:<99}.mp4': format {video_key:<99} is not allowed",
    ),
    "escaping video feature": (lambda i: set_video_key(i, "../../x"), "video feature '../../x': not a plain name"),
    "escaping data_path": (
        lambda i: i.update(data_path="../../{episode_index}.parquet"),
        "data_path '../../{episode_index}.parquet' leads outside the dataset folder",
    ),
}


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
@pytest.mark.parametrize("attack", sorted(LEROBOT_INFO_ATTACKS))
def test_hostile_lerobot_info_is_exit_2_with_a_short_message(tmp_path, version, attack):
    from reader_samples import edit_info

    folder = lerobot_of(version, tmp_path)
    edit, message = LEROBOT_INFO_ATTACKS[attack]
    edit_info(folder, edit)
    before = tree_hash(tmp_path)
    r = CliRunner().invoke(
        app, ["validate", str(folder), "-o", str(tmp_path / "v1"), "-j", "0", "--contract", CONTRACT]
    )
    assert r.exit_code == 2, r.output
    assert r.output.startswith(f"Error: {folder / 'meta' / 'info.json'}: {message}"), r.output
    assert len(r.output) < 1000 and (r.exception is None or isinstance(r.exception, SystemExit))
    assert tree_hash(tmp_path) == before and not (tmp_path / "v1").exists()


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_lerobot_info_nested_deeply_is_exit_2(tmp_path, version):
    folder = lerobot_of(version, tmp_path)
    (folder / "meta" / "info.json").write_text("[" * 100_000 + "]" * 100_000)
    r = CliRunner().invoke(app, ["validate", str(folder), "-j", "0", "--contract", CONTRACT])
    assert r.exit_code == 2, r.output
    assert r.output.startswith(
        f"Error: {folder / 'meta' / 'info.json'}: cannot read LeRobot metadata: JSON nested too deeply"
    ), r.output


def test_a_fifo_as_lerobot_info_is_refused_at_once(tmp_path):
    folder = lerobot_of("v2.1", tmp_path)
    (folder / "meta" / "info.json").unlink()
    os.mkfifo(folder / "meta" / "info.json")
    r = democli("validate", folder, "-j", "0", "--no-cache", "--contract", CONTRACT, "--input-format", "lerobot")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.startswith(
        f"Error: {folder / 'meta' / 'info.json'}: cannot read LeRobot metadata: "
        f"{folder / 'meta' / 'info.json'}: a FIFO (named pipe), not a regular file"
    ), r.stderr


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
@pytest.mark.parametrize("fps, shown", [(0, "0"), (-30, "-30"), (float("nan"), "nan"), (float("inf"), "inf")])
def test_lerobot_fps_that_is_no_rate_is_f216(tmp_path, version, fps, shown):
    from reader_samples import edit_info

    folder = lerobot_of(version, tmp_path)
    edit_info(folder, lambda info: info.update(fps=fps))
    report = validate(folder, contract=CONTRACT, select=("F2",), run=run_opts()).report
    f216 = [f["message"] for f in report["findings"] if f["code"] == "F216"]
    assert f216 == [
        f"info.json declares fps {shown}; a frame rate is a finite number above 0 "
        "(the recording's control rate, e.g. 30)"
    ]


# -- the environment failing a write is a run error, never a finding (docs/security.md) -------


@pytest.fixture
def full_tmpfs(tmp_path):
    """A 1 MB tmpfs, mounted for the test and unmounted whatever happens."""
    import subprocess

    mnt = tmp_path / "mnt"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or 'not root'})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=True)


def fill(mnt, leave_kb=0):
    """Fill the tmpfs, leaving about leave_kb free."""
    fd = os.open(mnt / "fill", os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        while os.write(fd, b"\0" * 4096):
            pass
    except OSError:
        pass
    finally:
        os.close(fd)
    if leave_kb:
        os.truncate(mnt / "fill", max(0, os.path.getsize(mnt / "fill") - leave_kb * 1024))


@pytest.fixture
def v1_of_three(tmp_path, clean_sample):
    from democli.synth import write_one

    raw = three_episodes(tmp_path, clean_sample)
    write_one(raw, 3, 1, "quaternion_scale")  # so clean --repair writes a repaired episode
    assert CliRunner().invoke(app, ["validate", str(raw), "-o", str(tmp_path / "v1"), "-j", "0"]).exit_code == 0
    return tmp_path / "v1"


DISK_FULL_RUNS = {
    "validate -o": lambda v1, mnt: ["validate", v1.parent / "raw", "-o", mnt / "out"],
    "clean --repair": lambda v1, mnt: ["clean", v1, "--repair", "quaternions", "-o", mnt / "out"],
    "export": lambda v1, mnt: ["export", v1, "--to", "lerobot", "-o", mnt / "out"],
    "report -o": lambda v1, mnt: ["report", v1, "-o", mnt / "out.html"],
    "--report-file": lambda v1, mnt: ["validate", v1, "--report-file", mnt / "out"],
    "dedup": lambda v1, mnt: ["dedup", v1, "-o", mnt / "out"],
    "filter": lambda v1, mnt: ["filter", v1, "-o", mnt / "out"],
    "split": lambda v1, mnt: [
        "split",
        v1,
        "--group-by",
        "",
        "--ratios",
        "train=0.5,val=0.25,test=0.25",
        "-o",
        mnt / "out",
    ],
    "normalize": lambda v1, mnt: ["normalize", v1, "--all-episodes", "-o", mnt / "out"],
    "append": lambda v1, mnt: ["append", v1, v1.parent / "raw", "--id-prefix", "b_", "-o", mnt / "out"],
    "annotate auto": lambda v1, mnt: ["annotate", "auto", v1, "-o", mnt / "out"],
    "trim": lambda v1, mnt: ["trim", v1, "-o", mnt / "out"],
    "merge": lambda v1, mnt: ["merge", v1, v1, "--names", "a,b", "-o", mnt / "out"],
    "export rlds": lambda v1, mnt: ["export", v1, "--to", "rlds", "-o", mnt / "out"],
}


@pytest.mark.parametrize("run", sorted(DISK_FULL_RUNS))
def test_a_full_disk_is_exit_2_and_leaves_nothing(full_tmpfs, v1_of_three, run):
    fill(full_tmpfs)
    before = tree_hash(v1_of_three.parent / "raw"), tree_hash(v1_of_three)
    r = democli(*DISK_FULL_RUNS[run](v1_of_three, full_tmpfs), "-j", "0")
    assert r.returncode == 2, r.stderr
    assert r.stderr.endswith(
        ": No space left on device\n  free some space on that filesystem, or choose another -o\n"
    ), r.stderr
    assert r.stderr.startswith(f"Error: cannot write {full_tmpfs}/"), r.stderr
    assert "internal error" not in r.stderr and "Traceback" not in r.stderr
    assert os.listdir(full_tmpfs) == ["fill"]  # no OUT, no 0-byte lock, no temp folder
    assert (tree_hash(v1_of_three.parent / "raw"), tree_hash(v1_of_three)) == before


@pytest.mark.parametrize("workers", ["0", "1", "2"])
def test_a_disk_filling_during_clean_repair_drops_no_episode(full_tmpfs, v1_of_three, workers):
    """-j 0 too: HDF5 meeting the full disk in process once crashed the interpreter (SIGSEGV) at
    exit after the error line; the episode is now built in memory and written by os.write."""
    fill(full_tmpfs, leave_kb=200)  # room for the lock and links, not for the repaired episode
    r = democli("clean", v1_of_three, "--repair", "quaternions", "-o", full_tmpfs / "out", "-j", workers)
    assert r.returncode == 2, r.stderr
    assert "Exception ignored" not in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.endswith(
        f"Error: cannot write {full_tmpfs / 'out'}: No space left on device\n"
        "  free some space on that filesystem, or choose another -o\n"
    ), r.stderr
    assert "F106" not in r.stdout + r.stderr
    assert os.listdir(full_tmpfs) == ["fill"]


@pytest.mark.parametrize("workers", ["0", "2"])
def test_a_disk_filling_during_trim_is_exit_2_naming_the_output(full_tmpfs, v1_of_three, workers):
    """trim writes every episode into its scratch folder beside OUT (as clean --repair and merge
    --map do, version.scratch_folder): a full disk there is the output's, named as OUT."""
    fill(full_tmpfs, leave_kb=200)
    r = democli("trim", v1_of_three, "-o", full_tmpfs / "out", "-j", workers)
    assert r.returncode == 2, r.stderr
    assert r.stderr == (
        f"Error: cannot write {full_tmpfs / 'out'}: No space left on device\n"
        "  free some space on that filesystem, or choose another -o\n"
    ), r.stderr
    assert "F106" not in r.stdout and os.listdir(full_tmpfs) == ["fill"]


@pytest.mark.parametrize(
    "out, message",
    [
        ("x" * 250, "the name is too long (250 bytes;"),
        ("/proc/x", "No such file or directory\n  /proc cannot hold democli's files; choose another -o"),
    ],
)
def test_an_out_that_cannot_be_created_is_exit_2(tmp_path, clean_sample, out, message):
    raw = three_episodes(tmp_path, clean_sample)
    for argv in (["validate", raw, "-o", out], ["validate", raw, "--report-file", out]):
        r = democli(*argv, "-j", "0", cwd=tmp_path)
        assert r.returncode == 2, r.stderr
        assert r.stderr.startswith("Error: cannot write ") and message in r.stderr, r.stderr
        assert "internal error" not in r.stderr
    assert sorted(os.listdir(tmp_path)) == ["raw"]


# -- links out of a LeRobot or RLDS folder: F108, never read, hashed or carried (docs/security.md) --


def link_out_of(folder, rel, tmp_path):
    """Move folder/rel outside the folder and leave a symbolic link to it: its bytes are the real
    file's, so a reader that followed the link would read (and hash) them without error."""
    from democli.version import file_hash

    target = tmp_path / "elsewhere" / rel.replace("/", "__")
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(folder / rel, target)
    (folder / rel).symlink_to(target)
    return file_hash(target)


def f108_and_codes(report):
    f108 = sorted((f["episode"], f["message"]) for f in report["findings"] if f["code"] == "F108")
    others = sorted(
        (f["code"], f["episode"] or "", f.get("key") or "") for f in report["findings"] if f["code"] != "F108"
    )
    return f108, others


LEROBOT_LINKS = {
    # version -> kind -> (file to link out, the episodes it leaves out)
    "v2.1": {
        "data": ("data/chunk-000/episode_000001.parquet", ["episode_000001"]),
        "video": ("videos/chunk-000/observation.images.top/episode_000001.mp4", ["episode_000001"]),
    },
    "v3.0": {
        "data": ("data/chunk-000/file-000.parquet", ["episode_000000", "episode_000001", "episode_000002"]),
        "video": (
            "videos/observation.image/chunk-000/file-000.mp4",
            ["episode_000000", "episode_000001", "episode_000002"],
        ),
    },
}


@pytest.mark.parametrize("kind", ["data", "video"])
@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_a_lerobot_file_linked_out_is_f108_and_never_read(tmp_path, version, kind):
    """Each episode the file serves is F108 naming it and nothing else changes; the version holds
    neither the file nor its hash, and verify finds it intact without it."""
    folder = lerobot_of(version, tmp_path / "in")
    args = ["--contract", CONTRACT, "-j", "0", "--no-cache", "--report-format", "json"]
    baseline = json.loads(CliRunner().invoke(app, ["validate", str(folder), *args]).stdout)
    rel, left_out = LEROBOT_LINKS[version][kind]
    digest = link_out_of(folder, rel, tmp_path)
    r = CliRunner().invoke(app, ["validate", str(folder), *args, "-o", str(tmp_path / "v1")])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    f108, others = f108_and_codes(report)
    message = f"{rel} is a symbolic link to a file outside {folder}; not followed"
    assert f108 == [(eid, message) for eid in left_out]
    _, before = f108_and_codes(baseline)
    # Nothing changes on any other episode, and nothing new is said of the dataset: the declared
    # counts (F201 totals and lengths, F205's frame count) count the unread episodes as declared.
    new, gone = set(others) - set(before), set(before) - set(others)
    assert not new, new
    assert all(eid in left_out or eid == "" for _, eid, _ in gone), gone
    assert report["episodes"]["checked"] == baseline["episodes"]["checked"]
    manifest = (tmp_path / "v1" / "dataset.json").read_text()
    assert digest not in manifest and rel not in manifest
    assert not [p for p in (tmp_path / "v1").rglob("*") if p.is_symlink()]
    from democli.verify import verify

    assert verify(tmp_path / "v1").ok


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_lerobot_metadata_linked_out_is_exit_2_naming_it(tmp_path, version):
    folder = lerobot_of(version, tmp_path / "in")
    rel = "meta/tasks.jsonl" if version == "v2.1" else "meta/tasks.parquet"
    link_out_of(folder, rel, tmp_path)
    before = tree_hash(tmp_path)
    r = CliRunner().invoke(
        app, ["validate", str(folder), "--contract", CONTRACT, "-j", "0", "-o", str(tmp_path / "v1")]
    )
    assert r.exit_code == 2, r.output
    assert r.output.startswith(
        f"Error: {folder / rel}: a symbolic link to a file outside {folder}; democli reads no LeRobot "
        "metadata from outside the dataset folder"
    ), r.output
    assert tree_hash(tmp_path) == before and not (tmp_path / "v1").exists()


def test_a_lerobot_link_that_stays_inside_is_read(tmp_path):
    """A link inside the folder is followed: it discloses nothing the folder does not hold."""
    folder = lerobot_of("v2.1", tmp_path / "in")
    rel = "data/chunk-000/episode_000001.parquet"
    (folder / "spare").mkdir()
    shutil.move(folder / rel, folder / "spare" / "ep1.parquet")
    (folder / rel).symlink_to(os.path.join("..", "..", "spare", "ep1.parquet"))
    report = validate(folder, contract=CONTRACT, run=run_opts()).report
    assert "F108" not in {f["code"] for f in report["findings"]}
    assert "episode_000001" not in {f["episode"] for f in report["findings"] if f["code"].startswith("F1")}


def rlds_real_copy(tmp_path):
    from conftest import shared_data

    src = shared_data("rlds/bridge_debug/1.0.0")
    folder = tmp_path / "in" / "bridge" / "1.0.0"
    folder.mkdir(parents=True)
    for p in src.iterdir():
        shutil.copyfile(p, folder / p.name)
    return folder


def test_an_rlds_shard_linked_out_is_f108_and_never_read(tmp_path):
    """The real bridge sample with its val shard a link out: each record dataset_info.json declares
    for it is F108 (train keeps its ids), the shard is not scanned, hashed or carried."""
    folder = rlds_real_copy(tmp_path)
    args = ["-j", "0", "--no-cache", "--report-format", "json", "--contract", CONTRACT]
    baseline = json.loads(CliRunner().invoke(app, ["validate", str(folder), *args]).stdout)
    shard = next(p.name for p in folder.iterdir() if "-val.tfrecord" in p.name)
    info = json.loads((folder / "dataset_info.json").read_text())
    declared = int(next(s for s in info["splits"] if s["name"] == "val")["shardLengths"][0])
    digest = link_out_of(folder, shard, tmp_path)
    r = CliRunner().invoke(app, ["validate", str(folder), *args, "-o", str(tmp_path / "v1")])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    f108, others = f108_and_codes(report)
    message = f"{shard} is a symbolic link to a file outside {folder}; not followed"
    assert f108 == [(f"val_{i:06d}", message) for i in range(declared)]
    _, before = f108_and_codes(baseline)
    assert others == sorted(o for o in before if not o[1].startswith("val_")), others
    manifest = (tmp_path / "v1" / "dataset.json").read_text()
    assert digest not in manifest and shard not in manifest
    from democli.verify import verify

    assert verify(tmp_path / "v1").ok


# -- episode surgery (trim, merge, export --fps / --image-size): the same refusals as every stage --

SURGERY_RUNS = {
    "trim": lambda v: ["trim", v, "--inside"],
    "merge": lambda v: ["merge", v, v.parent / "v1"],
    "export --fps": lambda v: ["export", v, "--to", "rlds", "--fps", "5"],
    "export --image-size": lambda v: ["export", v, "--to", "lerobot", "--image-size", "32x48", "--image-fit", "crop"],
}


def surgery_run(run, version, *extra):
    argv = [str(a) for a in SURGERY_RUNS[run](version)]
    return CliRunner().invoke(app, [*argv, "-j", "0", "--report-format", "json", *extra])


@pytest.mark.parametrize("run", sorted(SURGERY_RUNS))
def test_surgery_does_not_read_a_symlink_out_of_the_version(split_version, run):
    link_out(split_version, "episode_000002")  # another episode's bytes: not what the manifest records
    out = split_version.parent / "out"
    before = tree_hash(split_version.parent)
    r = surgery_run(run, split_version, "-o", str(out))
    assert r.exit_code == 2, r.output
    assert "episode_000001.h5 is a symbolic link to a file outside" in r.output
    assert "Traceback" not in r.output
    assert not out.exists() and tree_hash(split_version.parent) == before


@pytest.mark.parametrize("run", sorted(SURGERY_RUNS))
def test_surgery_refuses_an_escaping_id_before_reading(split_version, run):
    manifest_with_id(split_version, "../v1/episodes/episode_000001")
    before = tree_hash(split_version.parent)
    out = split_version.parent / "out"
    r = surgery_run(run, split_version, "-o", str(out))
    assert r.exit_code == 2, r.output
    assert "unsafe episode id '../v1/episodes/episode_000001'" in r.output
    assert tree_hash(split_version.parent) == before and not out.exists()


@pytest.mark.parametrize("run", sorted(SURGERY_RUNS))
def test_surgery_on_a_truncated_episode_is_a_message_not_a_traceback(split_version, run):
    path = split_version / "episodes" / "episode_000001.h5"
    data = path.read_bytes()
    path.unlink()  # a hard link to v1's file: write a new file, so v1 keeps its bytes
    path.write_bytes(data[: len(data) // 3])
    out = split_version.parent / "out"
    r = surgery_run(run, split_version, "-o", str(out))
    assert "Traceback" not in r.output and "internal error" not in r.output, r.output
    if r.exit_code == 0:  # trim and merge record it like any stage: a finding naming the episode
        doc = json.loads((out / "reports" / f"{run.split()[0]}.json").read_text())
        named = [f["code"] for f in doc["findings"] if (f["episode"] or "").endswith("episode_000001")]
        assert named[:1] == ["F106"], doc["findings"]  # merge names it with its source's prefix
    else:
        assert r.exit_code == 2 and "episode_000001" in r.output, r.output
        assert not out.exists()


@pytest.mark.parametrize("run", sorted(SURGERY_RUNS))
def test_surgery_onto_a_full_disk_is_exit_2_and_leaves_nothing(full_tmpfs, split_version, run):
    fill(full_tmpfs)
    before = tree_hash(split_version.parent)
    r = democli(*SURGERY_RUNS[run](split_version), "-o", full_tmpfs / "out", "-j", "0")
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith(f"Error: cannot write {full_tmpfs}/"), r.stderr
    assert "No space left on device" in r.stderr and "Traceback" not in r.stderr
    assert os.listdir(full_tmpfs) == ["fill"]
    assert tree_hash(split_version.parent) == before


def validate_json(folder):
    args = ["--contract", CONTRACT, "-j", "0", "--no-cache", "--report-format", "json"]
    r = CliRunner().invoke(app, ["validate", str(folder), *args])
    assert r.exit_code in (0, 1), r.output
    return json.loads(r.stdout)


def test_a_published_v30_file_linked_out_keeps_its_real_f201_and_adds_none(tmp_path):
    """The real v3.0 sample as published (info.json keeps total_frames 14983 from the full dataset;
    its 3 episodes hold 899 rows) with its one data file a link out: the 3 episodes are F108 and the
    real F201 still says 899, the unread episodes counted at the lengths their metadata declares.
    No count is compared with rows that were not read (no F201 per episode or for meta/episodes, no
    F205 frame count). The missing video was those episodes' (F203 is said of listed episodes)."""
    from conftest import shared_data

    folder = tmp_path / "in"
    shutil.copytree(shared_data("lerobot/reachy2_apple_storage_v30"), folder)
    for p in folder.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    _, before = f108_and_codes(validate_json(folder))
    link_out_of(folder, "data/chunk-000/file-000.parquet", tmp_path)
    report = validate_json(folder)
    f108, after = f108_and_codes(report)
    assert [eid for eid, _ in f108] == ["episode_000000", "episode_000001", "episode_000002"]
    assert [f["message"] for f in report["findings"] if f["code"] == "F201"] == [
        "info.json declares total_frames 14983, the data holds 899 frames, counting the 3 episodes left out "
        "(F108) at their declared length"
    ]
    assert set(after) - set(before) == set(), after
    # what the format rules no longer say: their missing video (the data rules, over no rows, say nothing)
    gone = set(before) - set(after)
    assert {o for o in gone if o[1] == "" and o[0].startswith("F")} == {("F203", "", "observation.image")}


def test_a_left_out_episode_without_a_declared_length_leaves_total_frames_uncompared(tmp_path):
    """v2.1 (the real dobot sample, 2 of its 10 episodes present): episode 1's data file linked out.
    With its declared length it counts as declared (the same total as when it was read); without
    one, total_frames cannot be counted and is not compared; total_episodes still is."""
    folder = lerobot_of("v2.1", tmp_path / "in")

    def totals(report):
        return sorted(
            f["message"].split(",")[0] for f in report["findings"] if f["code"] == "F201" and f["episode"] is None
        )

    read = totals(validate_json(folder))
    assert "info.json declares total_frames 2280" in read  # 8 episodes' data files are absent (F203)
    link_out_of(folder, "data/chunk-000/episode_000001.parquet", tmp_path)
    assert totals(validate_json(folder)) == read
    path = folder / "meta" / "episodes.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    rows[1].pop("length")
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert totals(validate_json(folder)) == [t for t in read if "total_frames" not in t]


# ---- issue 19, the second adversarial pass (docs/security.md section 7)


def hostile_named_file(tmp_path, kind):
    """A file a user names with an option: a FIFO with no writer, a device, binary bytes or a folder."""
    if kind == "device":
        return "/dev/zero", "a character device, not a regular file; democli reads only regular files"
    path = tmp_path / f"named.{kind}"
    if kind == "fifo":
        os.mkfifo(path)
        return str(path), "a FIFO (named pipe), not a regular file; democli reads only regular files"
    if kind == "folder":
        path.mkdir()
        return str(path), "a folder, not a regular file; democli reads only regular files"
    path.write_bytes(b"ep\xd0\x00\xff" * 100)
    return str(path), None


@pytest.mark.parametrize("kind", ["fifo", "device", "binary", "folder"])
@pytest.mark.parametrize("option", ["--drop-ids", "--keep-ids", "--map"])
def test_an_id_list_or_map_that_is_no_text_file_is_exit_2_at_once(split_version, tmp_path, option, kind):
    """filter's id lists and merge's --map read their file with safepath.read_named_text: a FIFO
    (read_text blocked on it for ever) or /dev/zero (read for ever) is refused before a byte is
    read, binary bytes are "not UTF-8", and nothing is written."""
    (tmp_path / "named").mkdir()
    path, reason = hostile_named_file(tmp_path / "named", kind)
    v1, out = tmp_path / "v1", tmp_path / "out"
    if option == "--map":
        argv = ["merge", v1, split_version, "--names", "a,b", "--map", f"b={path}", "-o", out, "-j", "0"]
    else:
        argv = ["filter", v1, option, path, "-o", out, "-j", "0"]
    before = tree_hash(tmp_path)
    r = democli(*argv)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    shown = f"Error: {option} {path}"
    if reason is None:
        assert r.stderr.startswith(f"{shown} is not UTF-8 text (byte 2)"), r.stderr
    else:
        assert r.stderr.startswith(f"{shown} cannot be read: {reason}"), r.stderr
    assert tree_hash(tmp_path) == before and not out.exists()


def test_an_id_list_over_its_limit_is_refused_naming_it(split_version, tmp_path, monkeypatch):
    from democli.pipeline import filter as pfilter

    monkeypatch.setattr(pfilter, "ID_LIST_LIMIT", 100)
    ids = tmp_path / "ids.txt"
    ids.write_text("episode_000001\n" * 7)  # 105 bytes
    r = CliRunner().invoke(app, ["filter", str(tmp_path / "v1"), "--drop-ids", str(ids), "-o", str(tmp_path / "o")])
    assert r.exit_code == 2
    assert r.output.startswith(f"Error: --drop-ids {ids}: over 100 bytes; a --drop-ids file is at most 100"), r.output
    ids.write_text("episode_000001\n" * 6)  # 90 bytes: read, and the one id dropped
    r = CliRunner().invoke(
        app, ["filter", str(tmp_path / "v1"), "--drop-ids", str(ids), "-o", str(tmp_path / "o"), "-j", "0"]
    )
    assert r.exit_code == 0, r.output
    kept = {e["id"] for e in json.loads((tmp_path / "o" / "dataset.json").read_text())["episodes"]}
    assert kept == {"episode_000000", "episode_000002", "episode_000003"}


@pytest.mark.parametrize("plant", ["link out", "fifo"])
@pytest.mark.parametrize("stage", ["normalize", "filter", "dedup"])
def test_a_version_sidecar_planted_as_a_link_out_or_a_fifo_is_exit_2(split_version, tmp_path, stage, plant):
    """splits.json of a version replaced by a link to a file outside it (its bytes the real ones, so
    a reader following it would go on without error) or a FIFO: normalize read the link (statistics
    from outside the dataset) and said "no splits.json" of the FIFO; filter and dedup carried the
    linked bytes into their output. version.read_sidecar reads sidecars as regular files inside."""
    sidecar = split_version / "splits.json"
    outside = tmp_path / "elsewhere.json"
    shutil.move(sidecar, outside)
    if plant == "fifo":
        os.mkfifo(sidecar)
    else:
        sidecar.symlink_to(outside)
    before = tree_hash(tmp_path)
    r = democli(stage, split_version, "-o", tmp_path / "out", "-j", "0", "--no-cache")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    if plant == "fifo":
        expected = f"Error: {sidecar}: a FIFO (named pipe), not a regular file; democli reads only regular files"
    else:
        expected = (
            f"Error: {split_version}: sidecar 'splits.json': leads out of {split_version} through a symbolic link"
        )
    assert r.stderr.startswith(expected), r.stderr
    assert tree_hash(tmp_path) == before and not (tmp_path / "out").exists()


@pytest.mark.parametrize("plant", ["fifo", "folder", "link"])
def test_a_thing_planted_at_the_lock_name_is_exit_2_naming_it(split_version, tmp_path, plant):
    """.OUT.lock planted as a FIFO, a folder or a link (to a file outside) was an internal error:
    the run now stops naming it, writes nothing and leaves it as it was."""
    lock = tmp_path / ".out.lock"
    outside = tmp_path / "precious.txt"
    outside.write_text("precious")
    {"fifo": lambda: os.mkfifo(lock), "folder": lock.mkdir, "link": lambda: lock.symlink_to(outside)}[plant]()
    before = tree_hash(tmp_path)
    r = CliRunner().invoke(app, ["filter", str(split_version), "-o", str(tmp_path / "out"), "-j", "0"])
    assert r.exit_code == 2, r.output
    what = {"fifo": "a FIFO", "folder": "a folder", "link": "a symbolic link"}[plant]
    assert r.output.startswith(
        f"Error: {tmp_path / 'out'}: its lock file {lock} is {what}, not a lock democli made; nothing was written"
    ), r.output
    assert tree_hash(tmp_path) == before


def test_report_o_onto_a_folder_is_exit_2_and_keeps_it(split_version, tmp_path):
    """`report -o page.html --force` where page.html is a folder was an internal error (the rename
    failed with EISDIR after the page was built); atomic_file now refuses a folder at once."""
    page = tmp_path / "page.html"
    page.mkdir()
    (page / "keep.txt").write_text("mine")
    before = tree_hash(tmp_path)
    r = CliRunner().invoke(app, ["report", str(split_version), "-o", str(page), "--force"])
    assert r.exit_code == 2, r.output
    assert r.output.startswith(f"Error: {page} is a folder, not a file"), r.output
    assert tree_hash(tmp_path) == before


@pytest.mark.parametrize("plant", ["link to a folder outside", "link to a file outside", "file"])
@pytest.mark.parametrize("stage", ["trim", "merge"])
def test_a_thing_planted_at_a_scratch_folders_name_is_never_written_through(split_version, tmp_path, stage, plant):
    """`.OUT.trim-PID` / `.OUT.merge-PID` planted (in-process, so PID is this one) as a link to a
    folder or a file outside, or as a file: version.scratch_folder removes the planted name (the
    link, not its target) and makes its own folder; the outside stays byte-identical, the output
    is complete and verified, and no scratch is left."""
    from democli.verify import verify

    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "keep.txt").write_text("precious")
    scratch = tmp_path / f".out.{stage}-{os.getpid()}"
    if plant == "file":
        scratch.write_text("planted")
    else:
        scratch.symlink_to(outside if "folder" in plant else outside / "keep.txt")
    before = tree_hash(outside)
    argv = [stage, str(split_version)] if stage == "trim" else ["merge", str(tmp_path / "v1"), str(split_version)]
    if stage == "merge":
        argv += ["--names", "a,b"]
    r = CliRunner().invoke(app, [*argv, "-o", str(tmp_path / "out"), "-j", "0", "--no-cache"])
    assert r.exit_code == 0, r.output
    assert tree_hash(outside) == before and (outside / "keep.txt").read_text() == "precious"
    assert not os.path.lexists(scratch)
    assert verify(tmp_path / "out").ok


@pytest.mark.parametrize(
    "value, shown", [("abc", "'abc'"), (np.array([1e300]), "1e+300"), (np.nan, "nan"), (True, "True")]
)
def test_robomimic_counts_that_are_no_numbers_are_f208_naming_the_episode(tmp_path, value, shown):
    """`/data@total` or a demo's `@num_samples` holding text, 1e300, NaN or a boolean was an
    internal error (int() of the attribute while the input was listed): now F208 says it is not a
    count, on the episode id the manifest uses (a folder's `a__demo_0`, which F208 misspelled as
    `a.hdf5__demo_0` for every count mismatch), and nothing else changes."""
    from reader_samples import robomimic_file

    from democli.synth import make_episode

    folder = tmp_path / "in"
    folder.mkdir()
    path = robomimic_file(folder / "a.hdf5", [make_episode(30, i)[0] for i in range(2)])
    baseline = validate(folder, contract=CONTRACT, input_format="robomimic", run=run_opts()).report
    with h5py.File(path, "a") as f:
        f["data"].attrs["total"] = value
        f["data/demo_1"].attrs["num_samples"] = value
        actions = int(f["data/demo_1/actions"].shape[0])
        total = actions + int(f["data/demo_0/actions"].shape[0])
    report = validate(folder, contract=CONTRACT, input_format="robomimic", run=run_opts()).report
    f208 = sorted((f["episode"] or "", f["message"]) for f in report["findings"] if f["code"] == "F208")
    assert f208 == [
        ("", f"/data@total is {shown}, not a count; the demos hold {total} actions"),
        ("a__demo_1", f"demo_1@num_samples is {shown}, not a count; its actions hold {actions}"),
    ]
    assert {f["episode"] for f in report["findings"]} <= {f["episode"] for f in baseline["findings"]} | {None}
    others = sorted((f["code"], f["episode"] or "") for f in report["findings"] if f["code"] != "F208")
    assert others == sorted((f["code"], f["episode"] or "") for f in baseline["findings"])


def grouped_or_robomimic(folder, layout, link_target):
    """Two episodes of ``layout`` in folder/a.hdf5 and a third that is an HDF5 external link to
    ``link_target`` (its group /episode_000009 or /data/demo_9); returns that episode's id and link path."""
    from reader_samples import robomimic_file

    from democli.synth import make_episode

    episodes = [make_episode(20, i)[0] for i in range(2)]
    path = folder / "a.hdf5"
    if layout == "robomimic":
        robomimic_file(path, episodes)
        with h5py.File(path, "a") as f:
            f["data/demo_9"] = h5py.ExternalLink(str(link_target), "/data/demo_0")
        return "a__demo_9", "/data/demo_9"
    with h5py.File(path, "w") as f:
        for i, ep in enumerate(episodes):
            g = f.create_group(f"episode_{i:06d}")
            g.create_dataset("timestamps", data=ep.timestamps)
            for k, v in ep.observations.items():
                g.create_dataset(f"obs/{k}", data=v)
            for k, v in ep.actions.items():
                g.create_dataset(f"actions/{k}", data=v)
        f["episode_000009"] = h5py.ExternalLink(str(link_target), "/episode_000000")
    return "a__episode_000009", "/episode_000009"


@pytest.mark.parametrize("layout", ["grouped", "robomimic"])
def test_an_episode_group_that_is_an_external_link_is_f103_and_its_file_never_opened(tmp_path, layout):
    """A grouped file's /episode_N or a robomimic /data/demo_N that is an HDF5 external link: the
    listing resolved it (`isinstance(f[k], h5py.Group)`), so HDF5 opened the file outside the
    dataset. The link target here is a FIFO with no writer: opening it would block, so a run that
    ends at all never opened it. The episode is listed with the one finding F103 naming the link;
    the other episodes' findings are those of the file without it."""
    folder = tmp_path / "in"
    folder.mkdir()
    fifo = tmp_path / "outside.h5"
    os.mkfifo(fifo)
    eid, where = grouped_or_robomimic(folder, layout, fifo)
    args = ["--input-format", layout, "--contract", CONTRACT, "-j", "0", "--no-cache", "--report-format", "json"]
    r = democli("validate", folder, *args)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    findings = json.loads(r.stdout)["findings"]
    mine = [(f["code"], f["message"]) for f in findings if f["episode"] == eid]
    assert mine == [("F103", f"{where}: external link to {fifo}:{where.replace('9', '0')}; not followed")]
    with h5py.File(folder / "a.hdf5", "a") as f:
        del f[where]
    baseline = validate(folder, contract=CONTRACT, input_format=layout, run=run_opts()).report["findings"]
    assert sorted((f["code"], f["episode"] or "") for f in findings if f["episode"] != eid) == sorted(
        (f["code"], f["episode"] or "") for f in baseline
    )


def test_a_link_loop_in_the_input_is_no_internal_error(tmp_path, clean_sample):
    """A link to itself (`loopy -> loopy`) beside the episodes made layout detection raise ELOOP
    (os.DirEntry.is_dir raises where Path.is_dir says False): an internal error. Found by the fuzz
    planting programs; now the loop is no folder and the episodes validate as without it."""
    raw = three_episodes(tmp_path, clean_sample)
    baseline = validate(raw, contract=CONTRACT, run=run_opts()).report
    (raw / "loopy").symlink_to("loopy")
    r = CliRunner().invoke(
        app, ["validate", str(raw), "--contract", str(CONTRACT), "-j", "0", "--report-format", "json"]
    )
    assert r.exit_code in (0, 1), r.output
    report = json.loads(r.stdout)
    assert report["episodes"] == baseline["episodes"]
    assert sorted(f["code"] for f in report["findings"]) == sorted(f["code"] for f in baseline["findings"])


@pytest.mark.parametrize("kind", ["fifo", "link-out"])
def test_a_version_manifest_that_is_not_a_regular_file_is_refused_by_every_reader_of_it(tmp_path, clean_sample, kind):
    """dataset.json as a FIFO hung every stage and `democli status`; as a link out of the version it was
    read (and trusted). Both are exit 2 naming the file, from the one manifest reader."""
    from democli.version import MANIFEST

    import subprocess
    import sys

    v1 = tmp_path / "build" / "01-validate"
    validate(clean_sample, out=v1, run=run_opts())
    manifest = v1 / MANIFEST
    outside = tmp_path / "elsewhere.json"
    outside.write_bytes(manifest.read_bytes())
    manifest.unlink()
    if kind == "fifo":
        os.mkfifo(manifest)
    else:
        manifest.symlink_to(outside)
    for argv in (["info", str(v1)], ["split", str(v1), "-o", str(tmp_path / "s")]):
        r = subprocess.run([sys.executable, "-m", "democli", *argv], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, (argv, r.returncode, r.stderr)
        assert "dataset.json" in r.stderr and "Traceback" not in r.stderr, (argv, r.stderr)
    assert not (tmp_path / "s").exists()
    # status names the folder as unreadable (a link) or passes it by (a FIFO is no version), never reads it
    r = subprocess.run(
        [sys.executable, "-m", "democli", "status", str(tmp_path / "build")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert ("unreadable" in r.stdout) if kind == "link-out" else ("no version folders" in r.stdout), r.stdout
