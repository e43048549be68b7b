"""dedup against synthetic data with injected exact and near duplicates and hard negatives."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from conftest import snapshot, shared_data
from dedup_data import build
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
    found = {f["episode"]: (f["twin"], f["code"]) for f in result.report["findings"]}
    assert found == {copy: (orig, "Q301" if kind == "exact" else "Q302") for copy, (orig, kind) in truth.items()}
    removed = {r["episode"]: r["kept"] for r in result.removed}
    assert removed == {copy: orig for copy, (orig, _) in truth.items()}
    for r in result.removed:
        assert r["reason"] == "duplicate" and r["distance"] is not None
        assert (r["distance"] == 0.0) == (truth[r["episode"]][1] == "exact")
    # Sub-quadratic: far fewer candidate pairs than all pairs.
    n = result.report["episodes"]["checked"]
    assert result.candidates < n * (n - 1) / 2 / 3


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
    assert {f["episode"]: (f["twin"], f["code"]) for f in result.report["findings"]} == {
        "zz_exact_0": ("ep_001", "Q304"), "zz_near_0": ("ep_010", "Q304")}
    assert {r["episode"] for r in result.removed} == {"zz_exact_0", "zz_near_0"}
    assert snapshot(old) == before


def test_dtw_numpy_and_numba_agree_and_band_tolerates_shift():
    rng = np.random.default_rng(0)
    a = np.cumsum(rng.normal(size=(80, 3)), axis=0)
    b = np.concatenate([np.repeat(a[:1], 4, axis=0), a])
    assert stage.dtw_distance(a, b, use_numba=False) == pytest.approx(0.0, abs=1e-12)
    c = a + rng.normal(0, 0.5, a.shape)
    assert stage.dtw_distance(a, c) == pytest.approx(stage.dtw_distance(a, c, use_numba=False), rel=1e-9)
    assert stage.exact_hash(a, 0.01) == stage.exact_hash(a + 1e-6, 0.01)


def test_bridge_train_val_leakage(tmp_path):
    from democli.formats import READERS

    data = shared_data("rlds/bridge_debug")
    if "rlds" not in READERS:
        pytest.skip("the RLDS reader is not registered yet (democli.formats.READERS has no 'rlds')")
    result = dedup(data, run=RUN)
    leaks = [f for f in result.report["findings"] if f["code"] == "Q303"]
    assert len(leaks) == 25 and len(result.report["findings"]) == 25
