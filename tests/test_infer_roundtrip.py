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
EXPORTS = ["lerobot", "rlds", "robomimic", "act"]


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
    infer = _cli("contract", "infer", out)
    assert infer.returncode == 0, infer.stderr
    assert f'contract: "dataset-07-export-{to}"' in infer.stdout
    round_trip(out, tmp_path)
