"""export --image-size: the area resize on images whose block means are known, the shapes every target
records and holds, image statistics over the exported frames, and a real AV1 camera (decoded,
resized, re-encoded, the reason in the report)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from democli.errors import UsageError
from democli.exporters.resize import area_resize, fit_frames, parse_size, place
from democli.pipeline import RunOptions
from democli.pipeline.export import export

RUN = RunOptions(workers=0, cache_dir=None)


# -- the resize itself, on known blocks ------------------------------------------------------------


def test_whole_factor_reduction_gives_each_blocks_mean_rounded_half_up():
    blocks = np.array([[10, 20, 30], [40, 50, 60]])
    img = np.zeros((1, 4, 6, 1), dtype=np.uint8)
    for i in range(2):
        for j in range(3):  # a block holds b, b+1, b+2, b+3: mean b + 1.5, rounded half up to b + 2
            img[0, 2 * i : 2 * i + 2, 2 * j : 2 * j + 2, 0] = blocks[i, j] + np.array([[0, 1], [2, 3]])
    out = area_resize(img, (2, 3))
    assert out.dtype == np.uint8 and out.shape == (1, 2, 3, 1)
    assert out[0, :, :, 0].tolist() == (blocks + 2).tolist()


def test_fractional_and_enlarging_resizes_weight_by_covered_area():
    row = np.array([30, 60, 90], dtype=np.uint8).reshape(1, 1, 3, 1)
    # 3 -> 2 columns: [0, 1.5) holds 30 and half of 60, [1.5, 3) half of 60 and 90
    assert area_resize(row, (1, 2))[0, 0, :, 0].tolist() == [40, 80]
    # 2 -> 4: each pixel repeated
    pair = np.array([10, 20], dtype=np.uint16).reshape(1, 1, 2, 1)
    got = area_resize(pair, (1, 4))
    assert got.dtype == np.uint16 and got[0, 0, :, 0].tolist() == [10, 10, 20, 20]
    depth = np.array([[0.5, 1.5], [2.5, 3.5]], dtype=np.float32).reshape(1, 2, 2)
    assert area_resize(depth, (1, 1)).tolist() == [[[2.0]]]


@pytest.mark.parametrize("size", [(17, 23), (33, 70), (49, 69), (77, 91), (120, 50), (3, 140)])
def test_any_size_equals_the_area_average_by_its_definition(size):
    # The definition, written out: a weight per (output, source) pixel pair, the length of the source
    # pixel the output interval covers, divided by the interval's length.
    rng = np.random.default_rng(7)
    img = rng.integers(0, 256, (2, 50, 70, 3), dtype=np.uint8)

    def weights(n, m):
        edges = np.arange(m + 1) * n / m
        j = np.arange(n)
        return np.clip(np.minimum(edges[1:, None], j + 1) - np.maximum(edges[:-1, None], j), 0, None) * m / n

    want = np.einsum("ih,thwc,jw->tijc", weights(50, size[0]), img.astype(np.float64), weights(70, size[1]))
    got = area_resize(img, size)
    off = got.astype(np.float64) != np.floor(want + 0.5)
    # the only disagreements allowed are float ties: a mean within 1e-9 of a half, rounded either way
    assert np.all(np.abs(want[off] - np.floor(want[off]) - 0.5) < 1e-9)


def test_fit_pad_crop_and_stretch_place_the_image():
    p = place((480, 640), (224, 224), "pad")
    assert (p.scaled, p.offset) == ((168, 224), (28, 0))
    assert p.info()["pad"] == {"top": 28, "bottom": 28, "left": 0, "right": 0}
    assert place((480, 640), (224, 224), "crop").crop == (0, 80, 480, 480)
    assert place((480, 640), (224, 224), "stretch").scaled == (224, 224)
    img = np.full((2, 4, 8, 3), 200, dtype=np.uint8)
    padded = fit_frames(img, place((4, 8), (4, 4), "pad"))  # 4x8 -> 2x4 in the middle rows of 4x4
    assert padded.shape == (2, 4, 4, 3)
    assert padded[:, 1:3].min() == 200 and padded[:, 0].max() == 0 and padded[:, 3].max() == 0
    img[:, :, :2] = 0  # the outer columns differ: crop keeps only the middle four
    img[:, :, 6:] = 0
    assert fit_frames(img, place((4, 8), (2, 2), "crop")).min() == 200
    with pytest.raises(ValueError, match="--image-fit must be one of pad, crop, stretch"):
        place((4, 8), (2, 2), "blur")
    for bad in ("224", "0x10", "ax b", "10x10x3"):
        with pytest.raises(ValueError, match="--image-size takes HEIGHTxWIDTH"):
            parse_size(bad)
    assert parse_size("96x128") == (96, 128)


# -- every target, from a synthetic version -----------------------------------------------------------


@pytest.fixture(scope="module")
def version(tmp_path_factory) -> Path:
    from democli.pipeline.normalize import normalize
    from democli.pipeline.split import split
    from democli.pipeline.validate import validate
    from democli.synth import synthesize

    base = tmp_path_factory.mktemp("resize")
    synthesize(base / "raw", episodes=4, seed=5, faults="none", workers=1)
    validate(base / "raw", out=base / "v1", run=RUN)
    split(base / "v1", out=base / "v2", run=RUN)
    normalize(base / "v2", out=base / "v3", run=RUN)
    return base / "v3"


def _first(version: Path) -> tuple[str, np.ndarray]:
    """The first exported episode (train, by id) and its source wrist frames (96x96x3)."""
    from democli.exporters.check import SourceEpisodes

    s = json.loads((version / "splits.json").read_text())["episodes"]
    eid = sorted(i for i in s if s[i] == "train")[0]
    return eid, SourceEpisodes(version).images(eid)["wrist"]


def _blocks(frames: np.ndarray, bh: int, bw: int) -> np.ndarray:
    """Block means rounded half up, in integers (independent of the resize code)."""
    t, h, w, c = frames.shape
    sums = frames.astype(np.int64).reshape(t, h // bh, bh, w // bw, bw, c).sum(axis=(2, 4))
    n = bh * bw
    return ((2 * sums + n) // (2 * n)).astype(np.uint8)


def _exported_wrist(to: str, out: Path, eid: str) -> np.ndarray:
    """The wrist frames of episode ``eid`` as the export holds them, read back without democli's view."""
    emap = json.loads((out / "episode_map.json").read_text())["episodes"][eid]
    if to == "diffusion-policy":
        from democli.exporters import zarr2

        ends = zarr2.read(out / "replay_buffer.zarr" / "meta/episode_ends")
        lo = 0 if emap["index"] == 0 else int(ends[emap["index"] - 1])
        return zarr2.read(out / "replay_buffer.zarr" / "data/wrist")[lo : int(ends[emap["index"]])]
    if to == "lerobot":
        import io

        import pyarrow.parquet as pq
        from PIL import Image

        t = pq.read_table(out / emap["data"]).to_pydict()
        rows = [i for i, e in enumerate(t["episode_index"]) if e == emap["index"]]
        return np.stack([np.asarray(Image.open(io.BytesIO(t["observation.images.wrist"][i]["bytes"]))) for i in rows])
    if to == "rlds":
        from democli.formats import open_input

        inp = open_input(out / "raw" / "1.0.0")
        ref = next(r for r in inp.refs if r.locator == emap["locator"])
        with inp.open(ref) as ep:
            return np.asarray(ep.read("observations/wrist"))
    import h5py

    if to == "robomimic":
        with h5py.File(out / "dataset.hdf5", "r") as f:
            return f[f"data/{emap['demo']}/obs/wrist_image"][()]
    with h5py.File(out / emap["file"], "r") as f:  # act
        return f["observations/images/wrist"][()]


# (format, size, fit, the known truth from the 96x96 source, the shape the format's metadata records)
CASES = [
    ("lerobot", "64x48", "pad", lambda f: np.pad(_blocks(f, 2, 2), ((0, 0), (8, 8), (0, 0), (0, 0)))),
    ("rlds", "32x48", "stretch", lambda f: _blocks(f, 3, 2)),
    ("robomimic", "48x24", "crop", lambda f: _blocks(f[:, :, 24:72], 2, 2)),
    ("act", "24x24", "pad", lambda f: _blocks(f, 4, 4)),
    ("diffusion-policy", "48x32", "pad", lambda f: np.pad(_blocks(f, 3, 3), ((0, 0), (8, 8), (0, 0), (0, 0)))),
]


@pytest.mark.parametrize("to,size,fit,truth", CASES, ids=[c[0] for c in CASES])
def test_every_target_holds_the_area_averaged_frames_and_says_their_shape(version, tmp_path, to, size, fit, truth):
    out = tmp_path / to
    export(version, to=to, out=out, image_size=size, image_fit=fit, run=RUN)
    h, w = map(int, size.split("x"))
    eid, source = _first(version)
    got = _exported_wrist(to, out, eid)
    assert got.shape == (len(source), h, w, 3)
    np.testing.assert_array_equal(got, truth(source))
    doc = json.loads((out / "export.json").read_text())
    assert doc["options"]["image_size"] == size and doc["image_size"]["fit"] == fit
    assert doc["image_size"]["cameras"]["wrist"]["from"] == [96, 96]
    report = json.loads((out / "reports" / "export.json").read_text())
    assert report["export"]["image_size"] == doc["image_size"]
    card = (out / "README.md").read_text()
    assert f"| wrist | {h}x{w}x3 |" in card and f"--image-size {h}x{w} --image-fit {fit}" in card
    # the format's own record of the shape
    if to == "lerobot":
        feats = json.loads((out / "meta" / "info.json").read_text())["features"]
        assert feats["observation.images.wrist"]["shape"] == [h, w, 3]
        assert feats["observation.images.external"]["shape"] == [h, w, 3]
    elif to == "rlds":
        feats = json.loads((out / "raw" / "1.0.0" / "features.json").read_text())
        obs = feats["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]["features"]
        dims = obs["observation"]["featuresDict"]["features"]["wrist"]["image"]["shape"]["dimensions"]
        assert dims == [str(h), str(w), "3"]
    elif to == "diffusion-policy":
        import yaml

        cfg = yaml.safe_load((out / "config.yaml").read_text())
        assert cfg["shape_meta"]["obs"]["wrist"]["shape"] == [3, h, w]
        zattr = json.loads((out / "replay_buffer.zarr" / "data" / "wrist" / ".zarray").read_text())
        assert zattr["shape"][1:] == [h, w, 3] and zattr["chunks"][1:] == [h, w, 3]


def test_image_statistics_describe_the_exported_frames(version, tmp_path):
    from democli.formats import open_input
    from democli.stages.normalize import IMAGE_FRAMES

    out = tmp_path / "lr"
    export(version, to="lerobot", out=out, image_size="64x48", image_fit="pad", run=RUN)
    stats = json.loads((out / "meta" / "stats.json").read_text())["observation.images.wrist"]
    # the truth: normalize's sample (IMAGE_FRAMES evenly spaced frames per train episode) of the exported frames
    splits = json.loads((version / "splits.json").read_text())["episodes"]
    emap = json.loads((out / "episode_map.json").read_text())["episodes"]
    sample = []
    inp = open_input(out)
    by_index = {v["index"]: k for k, v in emap.items()}
    for ref in inp.refs:
        eid = by_index[int(ref.id.rsplit("_", 1)[1])]
        if splits[eid] != "train":
            continue
        frames = _exported_wrist("lerobot", out, eid)
        picks = np.unique(np.linspace(0, len(frames) - 1, min(IMAGE_FRAMES, len(frames))).round().astype(int))
        sample.append(frames[picks])
    pixels = np.concatenate(sample).reshape(-1, 3).astype(np.float64) / 255.0
    np.testing.assert_allclose(np.ravel(stats["mean"]), pixels.mean(axis=0), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.ravel(stats["std"]), pixels.std(axis=0), rtol=0, atol=1e-9)
    assert stats["count"] == [len(pixels)]
    source = json.loads((version / "stats.json").read_text())["features"]["observations/image_wrist"]
    assert not np.allclose(np.ravel(stats["mean"]), np.ravel(source["mean"]))  # the black borders count
    doc = json.loads((out / "export.json").read_text())
    assert "observations/image_wrist" in doc["stats"]["computed_by_export"]
    assert "observations/image_wrist" not in doc["stats"]["from_stats_json"]


def test_refusals_exit_2_and_write_nothing(version, tmp_path):
    from typer.testing import CliRunner

    from democli.cli.app import app

    for args, message in (
        (["--image-size", "224"], "--image-size takes HEIGHTxWIDTH in pixels, such as 224x224; got '224'"),
        (["--image-size", "64x64", "--image-fit", "blur"], "--image-fit must be one of pad, crop, stretch"),
    ):
        r = CliRunner().invoke(app, ["export", str(version), "--to", "act", "-o", str(tmp_path / "x"), *args])
        assert r.exit_code == 2 and message in r.output, r.output
        assert not (tmp_path / "x").exists()
    with pytest.raises(UsageError, match="--image-size takes HEIGHTxWIDTH"):
        export(version, to="act", out=tmp_path / "y", image_size="64x64x3", run=RUN)
    assert not (tmp_path / "y").exists()


@pytest.mark.parametrize("to", ["act", "diffusion-policy"])
def test_verify_compares_with_the_source_as_resized_and_downsampled(version, tmp_path, to):
    # ACT and Diffusion Policy are checked value by value by democli (no installable consumer): the
    # check reads the source through the export's view, so a resized, downsampled export verifies,
    # and one changed pixel does not.
    import h5py

    from democli.exporters import EXPORTERS, Mismatch

    out = tmp_path / to
    result = export(version, to=to, out=out, image_size="48x40", fps=5, verify=True, run=RUN)
    assert result.verify["status"] == "layout-checked", result.verify
    if to == "act":
        eid, _source = _first(version)
        rel = json.loads((out / "episode_map.json").read_text())["episodes"][eid]["file"]
        with h5py.File(out / rel, "r+") as f:
            f["observations/images/wrist"][0, 0, 0, 0] ^= 1
        with pytest.raises(Mismatch):
            EXPORTERS[to].verify(out, version)


def test_the_source_size_is_left_as_it_is(version, tmp_path):
    out = tmp_path / "same"
    export(version, to="act", out=out, image_size="96x96", run=RUN)
    eid, source = _first(version)
    np.testing.assert_array_equal(_exported_wrist("act", out, eid), source)
    cams = json.loads((out / "export.json").read_text())["image_size"]["cameras"]
    assert cams == {"wrist": "already this size: not resized", "external": "already this size: not resized"}


# -- a real AV1 camera -----------------------------------------------------------------------------


def test_a_real_av1_camera_is_decoded_resized_and_re_encoded(tmp_path):
    pytest.importorskip("av")
    from camera_samples import KEY, contract_for, decoded, dobot_copy

    folder = dobot_copy(tmp_path, (0,))
    contract = contract_for(folder, tmp_path)
    out = tmp_path / "lr"
    export(folder, to="lerobot", out=out, video=True, image_size="96x128", contract=contract, run=RUN)
    key = "observation.images.top"
    info = json.loads((out / "meta" / "info.json").read_text())["features"][key]
    assert info["shape"] == [96, 128, 3]
    assert (info["info"]["video.height"], info["info"]["video.width"]) == (96, 128)
    report = json.loads((out / "reports" / "export.json").read_text())
    assert report["export"]["video_copy"] == {
        key: f"{KEY} is resized from 480x640 to 96x128 (--image-size): its frames are decoded, resized and re-encoded"
    }
    src = np.stack(decoded(folder / "videos/chunk-000/observation.images.top/episode_000000.mp4"))
    got = np.stack(decoded(next((out / "videos" / key).rglob("*.mp4"))))
    assert got.shape == (len(src), 96, 128, 3)
    # 480x640 -> 96x128 is 5x5 blocks; AV1 at CRF 30 loses a little of it
    err = np.abs(got.astype(np.int16) - _blocks(src, 5, 5).astype(np.int16))
    assert err.mean() < 4.0, err.mean()
    stats = json.loads((out / "meta" / "stats.json").read_text())[key]
    assert stats["count"][0] > 0 and np.ravel(stats["mean"]).shape == (3,)
