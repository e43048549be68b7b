"""Hostile and malformed inputs: a clear finding or error, never a traceback, never a read outside IN."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from democli.cli.app import app
from democli.pipeline import RunOptions
from democli.pipeline.validate import validate

from conftest import copy_tree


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
        f["observations"].create_dataset("extra_sensor", shape=(10, 3), dtype="f4",
                                         external=[(str(raw), 0, h5py.h5f.UNLIMITED)])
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
    assert r.output == ("Error: two episode files give the id 'episode_000001': episode_000001.h5 and "
                        "episode_000001.hdf5\n  rename one of them; ids must be unique\n")


def test_timeout_becomes_a_finding_and_the_run_goes_on(tmp_path, clean_sample):
    data, episode = one_episode(tmp_path, clean_sample)
    shutil.copy(clean_sample / "episode_000001.h5", data)
    # A tiny limit: every episode overruns, each becomes F106, and validate still finishes.
    report = validate(data, run=run_opts(timeout_s=0.001)).report
    assert [f["code"] for f in report["findings"]] == ["F106", "F106"]
    assert "exceeded" in report["findings"][0]["message"]
