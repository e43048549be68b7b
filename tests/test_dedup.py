"""dedup against synthetic data with injected exact and near duplicates and hard negatives."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import snapshot, shared_data
from dedup_data import build, write_actions
from democli.pipeline import RunOptions
from democli.pipeline.dedup import dedup
from democli.stages import dedup as stage

RUN = RunOptions(workers=2, cache_dir=None)


@pytest.fixture(scope="module")
def dup_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("dedup") / "raw"
    truth = build(folder)
    return folder, truth


def test_finds_every_injected_duplicate_and_no_hard_negative(dup_folder):
    folder, truth = dup_folder
    result = dedup(folder, run=RUN)
    found = {p["episode"]: (p["twin"], p["code"]) for p in result.report["dedup"]["pairs"]}
    assert found == {copy: (orig, "Q301" if kind == "exact" else "Q302") for copy, (orig, kind) in truth.items()}
    removed = {r["episode"]: r["kept"] for r in result.removed}
    assert removed == {copy: orig for copy, (orig, _) in truth.items()}
    for r in result.removed:
        assert r["reason"] == "duplicate" and r["distance"] is not None
        assert (r["distance"] == 0.0) == (truth[r["episode"]][1] == "exact")
    # Sub-quadratic: far fewer candidate pairs than all pairs.
    n = result.report["episodes"]["checked"]
    assert result.candidates < n * (n - 1) / 2 / 3


def test_pairs_equal_all_pairs_dtw_and_do_not_depend_on_workers(dup_folder):
    """The driver keeps signatures only and reads a candidate pair's actions again to compare
    them: what it finds is what DTW on every pair of the held sequences finds, at any -j."""
    from democli.formats import open_input

    folder, truth = dup_folder
    inp = open_input(folder)
    ids = [ref.id for ref in inp.refs]
    seqs = [stage.dtw_sequence(inp.root, ref) for ref in inp.refs]
    hashes = [stage.exact_hash(s.astype(np.float64), 0.01) for s in seqs]
    expected = {}
    for i in range(len(seqs)):
        for j in range(i + 1, len(seqs)):
            d = 0.0 if hashes[i] == hashes[j] else stage.dtw_distance(seqs[i], seqs[j])
            if d < stage.NEAR_THRESHOLD:
                expected[(ids[j], ids[i])] = round(d, 6)  # the later id is the one the finding is on
    assert len(expected) == len(truth)
    serial = dedup(folder, run=RunOptions(workers=0, cache_dir=None))
    parallel = dedup(folder, run=RUN)
    assert {(p["episode"], p["twin"]): p["distance"] for p in serial.report["dedup"]["pairs"]} == expected
    assert json.dumps(serial.report, sort_keys=True) == json.dumps(parallel.report, sort_keys=True)
    assert serial.removed == parallel.removed


def test_against_never_removes_the_other_dataset(dup_folder, tmp_path):
    folder, truth = dup_folder
    new = tmp_path / "new"
    new.mkdir()
    for name in ("zz_exact_0", "zz_near_0", "ep_000"):
        shutil.copy(folder / f"{name}.h5", new / f"{name}.h5")
    old = tmp_path / "old"
    old.mkdir()
    for name in ("ep_001", "ep_010"):
        shutil.copy(folder / f"{name}.h5", old / f"{name}.h5")
    before = snapshot(old)
    result = dedup(new, against=old, run=RUN)
    assert {p["episode"]: (p["twin"], p["code"]) for p in result.report["dedup"]["pairs"]} == {
        "zz_exact_0": ("ep_001", "Q304"),
        "zz_near_0": ("ep_010", "Q304"),
    }
    assert {r["episode"] for r in result.removed} == {"zz_exact_0", "zz_near_0"}
    assert snapshot(old) == before


def test_empty_actions_are_skipped_with_a_reason_and_nothing_else_changes(dup_folder, tmp_path):
    """An episode of 0 frames, one whose action keys have 0 dimensions and one with a NaN action
    used to raise in the action reader (or in the report); each is now left out of the comparison,
    named in ``skipped`` with why, and every injected duplicate is still found, nothing more."""
    folder, truth = dup_folder
    work = tmp_path / "raw"
    shutil.copytree(folder, work)
    ep = h5py.File(work / "ep_000.h5", "r")
    meta = ep.attrs["metadata"]
    ep.close()
    actions = {"delta_ee": np.zeros((0, 6), np.float32), "gripper": np.zeros((0, 1), np.float32)}
    write_actions(work, "empty_frames", np.zeros(0), actions, json.loads(meta))
    wide0 = {"delta_ee": np.zeros((50, 0), np.float32)}
    write_actions(work, "empty_width", np.arange(50) * 0.1, wide0, json.loads(meta))
    nan = {"delta_ee": np.full((50, 6), np.nan, np.float32)}
    write_actions(work, "nan_actions", np.arange(50) * 0.1, nan, json.loads(meta))
    result = dedup(work, run=RUN)
    assert result.report["dedup"]["skipped"] == {
        "empty_frames": "0 frames of actions",
        "empty_width": "the action keys have 0 dimensions",
        "nan_actions": "non-finite actions",
    }
    assert result.report["skipped"] == ["empty_frames", "empty_width", "nan_actions"]
    assert result.report["findings"] and not [f for f in result.report["findings"] if f["code"] == "F106"]
    found = {p["episode"]: (p["twin"], p["code"]) for p in result.report["dedup"]["pairs"]}
    assert found == {copy: (orig, "Q301" if kind == "exact" else "Q302") for copy, (orig, kind) in truth.items()}
    # The same through the CLI: exit 0 (nothing is an error), no traceback, the reasons in the JSON.
    from typer.testing import CliRunner

    from democli.cli.app import app

    res = CliRunner().invoke(app, ["dedup", str(work), "--report-format", "json", "--workers", "1"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["dedup"]["skipped"]["empty_frames"] == "0 frames of actions"


def test_dtw_numpy_and_numba_agree_and_band_tolerates_shift():
    rng = np.random.default_rng(0)
    a = np.cumsum(rng.normal(size=(80, 3)), axis=0)
    b = np.concatenate([np.repeat(a[:1], 4, axis=0), a])
    assert stage.dtw_distance(a, b, use_numba=False) == pytest.approx(0.0, abs=1e-12)
    c = a + rng.normal(0, 0.5, a.shape)
    assert stage.dtw_distance(a, c) == pytest.approx(stage.dtw_distance(a, c, use_numba=False), rel=1e-9)
    assert stage.exact_hash(a, 0.01) == stage.exact_hash(a + 1e-6, 0.01)


_CACHE_PROBE = """
import numpy as np
from democli.stages import dedup
dedup.dtw_distance(np.zeros((20, 2)), np.ones((18, 2)))
kernel = dedup._numba_kernel()
print(sum(kernel.stats.cache_hits.values()), sum(kernel.stats.cache_misses.values()))
"""


def test_numba_dtw_is_compiled_once_and_loaded_from_the_cache_after(tmp_path):
    pytest.importorskip("numba")
    src = str(Path(stage.__file__).resolve().parents[2])
    environ = {
        **os.environ,
        "NUMBA_CACHE_DIR": str(tmp_path),
        "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")]),
    }
    runs = [
        subprocess.run(
            [sys.executable, "-c", _CACHE_PROBE], env=environ, capture_output=True, text=True, check=True
        ).stdout.split()
        for _ in range(2)
    ]
    assert runs[0] == ["0", "1"]  # the first process compiles and writes the cache
    assert sorted(p.suffix for p in tmp_path.rglob("*_dtw_banded*")) == [".nbc", ".nbi"]
    assert runs[1] == ["1", "0"]  # a second process loads it: no compile


def test_bridge_train_val_leakage(tmp_path):
    from democli.formats import READERS

    data = shared_data("rlds/bridge_debug")
    if "rlds" not in READERS:
        pytest.skip("the RLDS reader is not registered yet (democli.formats.READERS has no 'rlds')")
    result = dedup(data, run=RUN)
    leaks = [f for f in result.report["findings"] if f["code"] == "Q303"]
    assert len(leaks) == 25 and len(result.report["findings"]) == 25


def _with_contract(folder):
    from importlib import resources

    (folder / "contract.yaml").write_bytes(
        resources.files("democli").joinpath("contracts", "tabletop-pick-place.yaml").read_bytes()
    )


def test_keep_best_keeps_the_smoother_copy_and_breaks_ties_by_id(tmp_path):
    from dedup_data import write_actions
    from democli.synth import make_episode

    folder = tmp_path / "raw"
    build(folder, base=8, exact=0, near=0)
    _with_contract(folder)
    ep, _ = make_episode(21, 3)  # the same episode as ep_003
    pose = ep.observations["ee_pose"].copy()
    pose[40, :3] += 0.02  # a 2 cm spike: the jerkier copy, first by id
    write_actions(folder, "aa_jerky", ep.timestamps, ep.actions, ep.metadata, pose)
    # An identical copy of ep_005, later by id: same score, so the id decides.
    ep5, _ = make_episode(21, 5)
    write_actions(folder, "zz_twin", ep5.timestamps, ep5.actions, ep5.metadata, ep5.observations["ee_pose"])

    first = {r["episode"]: r["kept"] for r in dedup(folder, keep="first", run=RUN).removed}
    assert first == {"ep_003": "aa_jerky", "zz_twin": "ep_005"}
    best = dedup(folder, keep="best", run=RUN)
    removed = {r["episode"]: r for r in best.removed}
    assert {e: r["kept"] for e, r in removed.items()} == {"aa_jerky": "ep_003", "zz_twin": "ep_005"}
    assert removed["aa_jerky"]["score"] is not None


def test_keep_best_without_a_contract_is_a_usage_error(dup_folder):
    from democli.errors import UsageError

    folder, _ = dup_folder
    with pytest.raises(UsageError, match="contract"):
        dedup(folder, keep="best", run=RUN)


def test_candidate_grid_finds_every_pair_within_the_radius():
    # Brute force over a small cloud: the grid must return exactly the pairs within the radius.
    rng = np.random.default_rng(3)
    sigs = rng.normal(size=(400, 12)) * np.linspace(1.0, 0.05, 12)
    sigs[200:260] = sigs[:60] + rng.normal(0, 0.05, (60, 12))
    pairs, proposed = stage.candidate_pairs(sigs, 0.3)
    d = np.sqrt(((sigs[:, None] - sigs[None]) ** 2).sum(-1))
    ii, jj = np.nonzero(np.triu(d <= 0.3, 1))
    assert sorted(map(tuple, pairs.tolist())) == sorted(zip(ii.tolist(), jj.tolist()))
    assert len(ii) >= 60 and proposed < 400 * 399 / 2 / 4


def test_signature_ignores_a_few_frames_of_shift_and_noise():
    from dedup_data import action_episode, rerecord

    rng = np.random.default_rng(1)

    def sig(a):
        return stage.signature(np.concatenate([a["delta_ee"], a["gripper"]], 1).astype(np.float64))

    radius = stage.NEAR_THRESHOLD * stage.SIGNATURE_RADIUS_FACTOR
    others = []
    for i in range(12):
        ts, a, p, _ = action_episode(4, i)
        s = sig(a)
        for shift in (-3, 1, 5):
            assert np.linalg.norm(sig(rerecord(ts, a, p, rng, shift)[1]) - s) < radius / 2
        others.append(s)
    others = np.array(others)
    d = np.sqrt(((others[:, None] - others[None]) ** 2).sum(-1)) + np.eye(len(others)) * 9
    assert d.min() > radius


def test_cli_exit_codes_json_report_and_existing_out(tmp_path):
    from typer.testing import CliRunner

    from democli.cli.app import app
    from democli.pipeline.validate import validate

    runner = CliRunner()
    folder = tmp_path / "raw"
    build(folder, base=5, exact=1, near=0)
    _with_contract(folder)
    # Duplicates are warnings: the default --fail-on error passes, --fail-on warning fails.
    assert runner.invoke(app, ["dedup", str(folder)]).exit_code == 0
    res = runner.invoke(app, ["dedup", str(folder), "--fail-on", "warning", "--report-format", "json"])
    assert res.exit_code == 1, res.output
    report = json.loads(res.stdout)
    assert report["stage"] == "dedup" and report["counts"] == {"Q301": 1}
    (finding,) = report["findings"]
    assert set(finding) == {"code", "severity", "episode", "key", "frames", "message"}  # DESIGN §5's keys
    (pair,) = report["dedup"]["pairs"]
    assert (finding["episode"], pair["twin"], pair["distance"]) == ("zz_exact_0", "ep_001", 0.0)
    # With -o: exit 0 whatever was found; an existing OUT is refused (exit 2) unless --force.
    validate(folder, out=tmp_path / "v1", run=RUN)
    out = tmp_path / "v2"
    assert runner.invoke(app, ["dedup", str(tmp_path / "v1"), "-o", str(out), "--workers", "1"]).exit_code == 0
    removed = json.loads((out / "removed.json").read_text())
    assert [(r["episode"], r["kept"]) for r in removed["removed"]] == [("zz_exact_0", "ep_001")]
    again = runner.invoke(app, ["dedup", str(tmp_path / "v1"), "-o", str(out), "--workers", "1"])
    assert again.exit_code == 2 and "exists" in again.output
    assert (
        runner.invoke(app, ["dedup", str(tmp_path / "v1"), "-o", str(out), "--force", "--workers", "1"]).exit_code == 0
    )
    # An unknown --keep is a usage error.
    assert runner.invoke(app, ["dedup", str(tmp_path / "v1"), "--keep", "worst"]).exit_code == 2
