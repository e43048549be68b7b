"""normalize: train-only statistics equal numpy's, quantiles within the stated bound, stable merges."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from democli.errors import UsageError
from democli.pipeline import RunOptions
from democli.pipeline.normalize import normalize
from democli.pipeline.split import split
from democli.pipeline.validate import validate
from democli.stages import normalize as stage
from democli.synth import synthesize

from conftest import snapshot

RUN = RunOptions(workers=0, cache_dir=None)
KEYS = ("observations/joint_positions", "observations/ee_pose", "actions/delta_ee")


@pytest.fixture(scope="module")
def versions(tmp_path_factory) -> Path:
    """v1 (validated) and v2 (split), where val episodes are shifted so they differ from train."""
    root = tmp_path_factory.mktemp("norm")
    synthesize(root / "raw", episodes=30, seed=4, faults="none")
    validate(root / "raw", out=root / "v1", run=RUN)
    split(root / "v1", out=root / "v2", run=RUN)
    splits = json.loads((root / "v2" / "splits.json").read_text())["episodes"]
    for eid, s in splits.items():
        path = root / "v2" / "episodes" / f"{eid}.h5"
        if s == "val":  # a separate file, so v1 and the raw folder keep theirs
            data = path.read_bytes()
            path.unlink()
            path.write_bytes(data)
            with h5py.File(path, "r+") as f:
                f["observations/joint_positions"][...] = f["observations/joint_positions"][()] + 0.5
    return root


def arrays(version: Path, key: str, which: set[str] | None) -> np.ndarray:
    splits = json.loads((version / "splits.json").read_text())["episodes"]
    xs = []
    for eid in sorted(splits):
        if which is None or splits[eid] in which:
            with h5py.File(version / "episodes" / f"{eid}.h5", "r") as f:
                xs.append(f[key][()].astype(np.float64))
    return np.concatenate(xs)


def check_quantile(x: np.ndarray, got: float, q: float, width: float) -> None:
    s = np.sort(x)
    pos = q * (len(s) - 1)
    lo, hi = s[int(np.floor(pos))], s[int(np.ceil(pos))]
    assert lo - width <= got <= hi + width, (q, got, lo, hi, width)


def test_train_stats_equal_numpy_and_differ_from_all(versions, tmp_path):
    before = snapshot(versions / "v2")
    result = normalize(versions / "v2", out=tmp_path / "v3", run=RUN)
    stats = json.loads((tmp_path / "v3" / "stats.json").read_text())
    assert stats == json.loads(json.dumps(result.stats)) and stats["episodes"] == "train"
    assert snapshot(versions / "v2") == before
    assert "actions/gripper" not in stats["features"]  # its policy is none
    for key in KEYS:
        x = arrays(versions / "v2", key, {"train"})
        f = stats["features"][key]
        assert f["count"] == [len(x)]
        for name, ref in (("mean", x.mean(0)), ("std", x.std(0)), ("min", x.min(0)), ("max", x.max(0))):
            np.testing.assert_allclose(f[name], ref, rtol=1e-6, atol=1e-12)
        widths = stats["quantiles"]["bin_width"][key]
        for name, q in stage.QUANTILES.items():
            for d in range(x.shape[1]):
                check_quantile(x[:, d], f[name][d], q, widths[d])
    every = normalize(versions / "v2", all_episodes=True, run=RUN).stats
    assert every["episodes"] == "all"
    x_all = arrays(versions / "v2", KEYS[0], None)
    np.testing.assert_allclose(every["features"][KEYS[0]]["mean"], x_all.mean(0), rtol=1e-6)
    assert np.all(np.array(every["features"][KEYS[0]]["mean"]) > np.array(stats["features"][KEYS[0]]["mean"]) + 0.01)


def test_images_per_channel_in_unit_range(versions):
    stats = normalize(versions / "v2", run=RUN).stats
    f = stats["features"]["observations/image_wrist"]
    assert np.array(f["mean"]).shape == (3, 1, 1) and np.array(f["q99"]).shape == (3, 1, 1)
    assert 0.0 <= np.min(f["min"]) and np.max(f["max"]) <= 1.0
    assert stats["images"]["frames_per_episode"] == stage.IMAGE_FRAMES


def test_refuses_without_splits(versions):
    with pytest.raises(UsageError) as exc:
        normalize(versions / "v1", run=RUN)
    assert exc.value.message == (
        f"{versions / 'v1'} has no splits.json: statistics are computed on the train split only"
    )
    assert normalize(versions / "v1", all_episodes=True, run=RUN).stats["episodes"] == "all"


def test_same_bytes_with_one_and_two_workers(versions, tmp_path):
    normalize(versions / "v2", out=tmp_path / "a", run=RUN)
    normalize(versions / "v2", out=tmp_path / "b", run=RunOptions(workers=2, cache_dir=None))
    assert (tmp_path / "a" / "stats.json").read_bytes() == (tmp_path / "b" / "stats.json").read_bytes()


def test_zero_variance_dimension_is_reported(versions, tmp_path):
    v = tmp_path / "v2"
    shutil.copytree(versions / "v2", v)
    for path in (v / "episodes").glob("*.h5"):
        with h5py.File(path, "r+") as f:
            q = f["observations/joint_positions"][()]
            q[:, 6] = 0.25
            f["observations/joint_positions"][...] = q
    result = normalize(v, run=RUN)
    assert result.stats["zero_variance"] == {"observations/joint_positions": [6]}
    assert result.stats["features"]["observations/joint_positions"]["std"][6] == 0.0
    codes = [(f["code"], f["severity"], f["key"]) for f in result.report["findings"]]
    assert codes == [("V201", "warning", "observations/joint_positions")]


def test_merge_is_stable_for_large_offsets():
    rng = np.random.default_rng(0)
    x = 1.7e9 + rng.normal(0.0, 1e-3, (5000, 2))
    x[:, 1] = np.pi - np.abs(rng.normal(0.0, 1e-4, 5000))
    f = stage.plan_feature("observations/t", "vector", "mean_std", None, x[:100], 2)
    acc = stage.Accumulator(f)
    for chunk in np.array_split(x, 37):
        acc.add(stage.vector_partial(f, chunk))
    res = acc.result()
    np.testing.assert_allclose(res["std"], (x - x[0]).std(0), rtol=1e-6)
    np.testing.assert_allclose(res["mean"], x.mean(0), rtol=1e-12)
    for name, q in stage.QUANTILES.items():
        for d in range(2):
            check_quantile(x[:, d], res[name][d], q, f.width[d])


def test_image_stats_equal_numpy_on_the_sampled_frames(versions):
    stats = normalize(versions / "v2", run=RUN).stats
    splits = json.loads((versions / "v2" / "splits.json").read_text())["episodes"]
    frames = []
    for eid in sorted(e for e, s in splits.items() if s == "train"):
        with h5py.File(versions / "v2" / "episodes" / f"{eid}.h5", "r") as f:
            images = f["observations/image_external"]
            idx = np.unique(np.linspace(0, len(images) - 1, stage.IMAGE_FRAMES).round().astype(int))
            frames.append(np.stack([images[int(i)] for i in idx]).reshape(-1, 3) / 255.0)
    x = np.concatenate(frames)
    f = stats["features"]["observations/image_external"]
    for name, ref in (("mean", x.mean(0)), ("std", x.std(0)), ("min", x.min(0)), ("max", x.max(0))):
        np.testing.assert_allclose(np.array(f[name]).ravel(), ref, rtol=1e-6, atol=1e-12)
    for name, q in stage.QUANTILES.items():
        np.testing.assert_allclose(np.array(f[name]).ravel(), np.quantile(x, q, axis=0), atol=1e-9)


def test_histogram_merge_with_outliers_is_exact_and_order_free():
    """Bins far outside the declared range spill past the dense window; totals stay exact."""
    rng = np.random.default_rng(3)
    x = rng.uniform(-0.9, 0.9, (6000, 3))
    x[::97, 0] = 1e6  # far beyond any window: the sparse overflow
    x[5:400, 1] += 3.0  # a few episodes past the range: the window widens
    x[-50:, 2] = -5.0
    f = stage.plan_feature("actions/a", "vector", "mean_std", (-1.0, 1.0), None, 3)
    chunks = np.array_split(x, 40)
    results = []
    for order in (range(40), rng.permutation(40)):
        acc = stage.Accumulator(f)
        for i in order:
            acc.add(stage.vector_partial(f, chunks[i]))
        bins = np.floor((x - np.asarray(f.origin)) / np.asarray(f.width)).astype(np.int64)
        for d in range(3):
            keys, counts = np.unique(bins[:, d], return_counts=True)
            got_keys, got_counts = acc.hist.occupied(d)
            assert got_keys.tolist() == keys.tolist() and got_counts.tolist() == counts.tolist()
        results.append(acc.result())
    assert acc.hist.overflow, "the 1e6 values should not fit the dense window"
    for name in stage.QUANTILES:
        assert results[0][name] == results[1][name]
    for name, q in stage.QUANTILES.items():
        for d in range(3):
            check_quantile(x[:, d], results[0][name][d], q, f.width[d])


def test_constants_are_exact_and_the_mean_lies_within_min_and_max():
    """An all-zero dimension under a declared range whose low end is not a float (−3.2) and a
    constant 0.1: shifting by the origin and back must not leave 8.9e-16 as a mean or a spread,
    and no mean may leave [min, max], whatever the chunking (worker count)."""
    rng = np.random.default_rng(1)
    x = np.zeros((3001, 4), dtype=np.float64)
    x[:, 1] = np.float32(0.1)
    x[:, 2] = 0.7 + rng.normal(0.0, 1e-9, len(x))  # near-constant
    x[:, 3] = rng.uniform(-3.2, 3.2, len(x))
    f = stage.plan_feature("observations/q", "vector", "mean_std", (-3.2, 3.2), None, 4)
    results = []
    for parts in (1, 7, 50):
        acc = stage.Accumulator(f)
        for chunk in np.array_split(x, parts):
            acc.add(stage.vector_partial(f, chunk))
        res = acc.result()
        assert res["mean"][0] == 0.0 and res["std"][0] == 0.0
        assert res["mean"][1] == float(np.float32(0.1)) and res["std"][1] == 0.0
        assert res["min"] == x.min(0).tolist() and res["max"] == x.max(0).tolist()
        for d in range(4):
            assert res["min"][d] <= res["mean"][d] <= res["max"][d], (d, res["min"][d], res["mean"][d])
            for name in stage.QUANTILES:
                assert res["min"][d] <= res[name][d] <= res["max"][d]
        np.testing.assert_allclose(res["mean"], x.mean(0), rtol=1e-12, atol=1e-15)
        results.append(res)
    assert results[0]["min"] == results[1]["min"] == results[2]["min"]
