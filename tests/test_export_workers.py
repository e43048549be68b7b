"""export encodes in the workers (stages/export.py): the bytes written do not depend on how many
workers encoded them, every episode is encoded once through the shared runner's ordered map, the
per-episode image statistics come from the encoding pass, and a worker that fails is named."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from democli.errors import InputError
from democli.pipeline import RunOptions
from democli.pipeline.export import export

RUN = RunOptions(workers=2, cache_dir=None)


@pytest.fixture(scope="module")
def version(tmp_path_factory) -> Path:
    """A clean synthetic version with two cameras, splits.json and stats.json (read-only)."""
    from democli.pipeline.normalize import normalize
    from democli.pipeline.split import split
    from democli.pipeline.validate import validate
    from democli.synth import synthesize

    base = tmp_path_factory.mktemp("export-workers")
    synthesize(base / "raw", episodes=6, seed=11, faults="none", workers=2)
    validate(base / "raw", out=base / "v1", run=RUN)
    split(base / "v1", out=base / "v2", run=RUN)
    normalize(base / "v2", out=base / "v3", run=RUN)
    return base / "v3"


@pytest.fixture(scope="module")
def dobot(tmp_path_factory) -> Path:
    """The real LeRobot v2.1 sample with an AV1 camera, validated with its inferred draft and its
    clock gaps resampled (export refuses episodes off the clock)."""
    from conftest import shared_data
    from democli.infer import infer_contract
    from democli.pipeline.clean import clean
    from democli.pipeline.validate import validate

    path = shared_data("lerobot/dobot_cr5_v21")
    base = tmp_path_factory.mktemp("dobot")
    draft = base / "draft.yaml"
    draft.write_text(infer_contract(path).text)
    validate(path, contract=draft, out=base / "v1", run=RUN)
    clean(base / "v1", out=base / "v2", repairs=("resample",), run=RUN)
    return base / "v2"


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _same_bytes_for_any_workers(source: Path, to: str, tmp_path: Path) -> dict[str, bytes]:
    outs = {}
    for workers in (0, 1, 2):
        export(source, to=to, out=tmp_path / f"j{workers}", run=RunOptions(workers=workers, cache_dir=None))
        outs[workers] = _files(tmp_path / f"j{workers}")
    assert sorted(outs[0]) == sorted(outs[1]) == sorted(outs[2])
    for rel in outs[0]:
        assert outs[0][rel] == outs[1][rel] == outs[2][rel], rel
    return outs[0]


@pytest.mark.slow
def test_real_av1_sample_same_bytes_with_zero_one_or_two_workers(dobot, tmp_path):
    files = _same_bytes_for_any_workers(dobot, "lerobot", tmp_path)
    assert any(rel.startswith("data/") and rel.endswith(".parquet") for rel in files)


@pytest.mark.parametrize("to", ["lerobot", "rlds", "act", "robomimic", "diffusion-policy"])
def test_same_bytes_with_zero_one_or_two_workers(version, tmp_path, to):
    files = _same_bytes_for_any_workers(version, to, tmp_path)
    assert len(files) > 5


@pytest.mark.parametrize("lengths", [[5, 11, 16, 1, 40, 3], [16, 16, 32], [0, 7, 9, 0, 25], [3]])
def test_zarr_chunks_written_per_episode_are_the_bytes_of_one_writer(tmp_path, lengths):
    """Diffusion Policy's workers write the chunks inside their episode (zarr2.write_chunks) and the
    driver the ones episodes share: the array is the one a single ArrayWriter of every row writes."""
    from democli.exporters import zarr2

    rows = np.random.default_rng(0).integers(0, 255, (sum(lengths), 2, 3), dtype=np.uint8)
    zarr2.array(tmp_path / "one", rows, 8)
    split = zarr2.ArrayWriter(tmp_path / "parts", (2, 3), np.uint8, 8)
    start = 0
    for n in lengths:
        head, chunks, tail = zarr2.write_chunks(split.path, rows[start : start + n], start, 8)
        split.append(head)
        split.skip(chunks)
        split.append(tail)
        start += n
    split.close()
    assert _files(tmp_path / "one") == _files(tmp_path / "parts")


def test_row_groups_encoded_apart_are_the_bytes_of_one_parquet_writer(tmp_path):
    """LeRobot's workers encode each episode's row group (rowgroups.encode_table) and the driver joins
    them: the file is the one pyarrow's ParquetWriter writes from the same tables, and reads back."""
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    from democli.exporters.rowgroups import RowGroupFile, encode_table

    rng = np.random.default_rng(1)
    tables = []
    for n in (5, 300, 1, 77):
        blobs = [rng.integers(0, 255, int(rng.integers(0, 3000)), dtype=np.uint8).tobytes() for _ in range(n)]
        tables.append(
            pa.table(
                {
                    "state": pa.FixedSizeListArray.from_arrays(pa.array(rng.normal(size=3 * n), type=pa.float32()), 3),
                    "image": pa.StructArray.from_arrays(
                        [pa.array(blobs, type=pa.binary()), pa.array([None] * n, type=pa.string())],
                        names=["bytes", "path"],
                    ),
                    "index": pa.array(np.arange(n, dtype=np.int64)),
                }
            )
        )
    with pq.ParquetWriter(tmp_path / "one.parquet", tables[0].schema) as writer:
        for t in tables:
            writer.write_table(t)
    joined = RowGroupFile(tmp_path / "joined.parquet")
    for t in tables:
        joined.add(encode_table(t))
    joined.close()
    assert (tmp_path / "joined.parquet").read_bytes() == (tmp_path / "one.parquet").read_bytes()
    assert pq.read_table(tmp_path / "joined.parquet").equals(pa.concat_tables(tables))
    other = RowGroupFile(tmp_path / "other.parquet")
    other.add(encode_table(tables[0]))
    with pytest.raises(ValueError, match="schema differs"):
        other.add(encode_table(tables[0].drop_columns(["index"])))
    other.close()


def test_every_episode_is_encoded_once_through_the_ordered_map(version, tmp_path, monkeypatch):
    import democli.pipeline as pe  # the runner's ordered map, which run_stage's setup.map calls
    from democli.stages.export import encode_episode

    seen: list[tuple[object, list[str]]] = []
    real = pe.run_map_ordered

    def spy(fn, context, items, run, on_failure, *kept):
        if fn is encode_episode:
            seen.append((context.format, [task.info.id for _ref, task in items]))
        return real(fn, context, items, run, on_failure, *kept)

    monkeypatch.setattr(pe, "run_map_ordered", spy)
    export(version, to="rlds", out=tmp_path / "rlds", run=RUN)
    order = json.loads((tmp_path / "rlds" / "episode_map.json").read_text())["episodes"]
    assert seen == [("rlds", sorted(order, key=lambda i: order[i]["index"]))]


def test_a_failed_encoding_names_the_episode_and_writes_nothing(version, tmp_path, monkeypatch):
    import democli.pipeline as pe  # the runner's ordered map, which run_stage's setup.map calls
    from democli.executors import Failure

    real = pe.run_map_ordered
    victim: list[str] = []

    def failing(fn, context, items, run, on_failure, *kept):
        results = real(fn, context, items, run, on_failure, *kept)
        if getattr(context, "format", None) is None:  # the facts pass
            yield from results
            return
        for (ref, _task), result in zip(items, results):
            if len(victim) == 0 and _task.index == 2:
                victim.append(ref.id)
                result = on_failure((ref, _task), Failure("timeout", "worker timed out after 600 s"))
            yield result

    monkeypatch.setattr(pe, "run_map_ordered", failing)
    out = tmp_path / "lr"
    with pytest.raises(InputError) as info:
        export(version, to="lerobot", out=out, run=RUN)
    assert victim and f"episode {victim[0]} cannot be exported: worker timed out" in str(info.value)
    assert info.value.exit_code == 2
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_episode_image_statistics_are_the_sampled_source_frames(version, tmp_path):
    """meta/episodes' stats/observation.images.<cam>/* equal the statistics of the 8 sampled frames
    of the source, computed here from the pixels (the encoding pass takes them)."""
    import pyarrow.parquet as pq

    from democli.exporters.check import SourceEpisodes

    export(version, to="lerobot", out=tmp_path / "lr", run=RUN)
    rows = pq.read_table(tmp_path / "lr" / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    emap = json.loads((tmp_path / "lr" / "episode_map.json").read_text())["episodes"]
    src = SourceEpisodes(version)
    checked = 0
    for eid, place in emap.items():
        row = rows[place["index"]]
        for cam, frames in src.images(eid).items():
            picks = np.unique(np.linspace(0, len(frames) - 1, 8).round().astype(int))
            pixels = frames[picks].reshape(-1, frames.shape[-1]).astype(np.float64) / 255.0
            key = f"stats/observation.images.{cam}"
            np.testing.assert_allclose(np.ravel(row[f"{key}/mean"]), pixels.mean(axis=0), rtol=0, atol=1e-9)
            np.testing.assert_allclose(np.ravel(row[f"{key}/std"]), pixels.std(axis=0), rtol=0, atol=1e-9)
            np.testing.assert_array_equal(np.ravel(row[f"{key}/max"]), pixels.max(axis=0))
            assert row[f"{key}/count"] == [len(picks)]
            checked += 1
    assert checked == 2 * len(emap)


@pytest.mark.parametrize("shape", [(4, 7, 9, 3), (3, 5, 6), (2, 6, 3, 4), (2, 6, 3, 2), (2, 1, 1, 3), (2, 5, 4, 1)])
def test_png_frames_decode_to_exactly_the_pixels(shape):
    from PIL import Image

    from democli.exporters.lerobot import png_frames

    x = np.random.default_rng(sum(shape)).integers(0, 256, shape, dtype=np.uint8)
    x[0] = 255  # a flat frame, and wrap-around differences below it
    encoded = png_frames(x)
    assert len(encoded) == len(x)
    for data, frame in zip(encoded, x):
        got = np.asarray(Image.open(io.BytesIO(data)))
        assert got.reshape(frame.shape).dtype == np.uint8 and np.array_equal(got.reshape(frame.shape), frame)
    wide = np.random.default_rng(1).integers(0, 65535, (2, 4, 4), dtype=np.uint16)  # Pillow's path
    assert [np.array_equal(np.asarray(Image.open(io.BytesIO(b))), f) for b, f in zip(png_frames(wide), wide)] == [
        True,
        True,
    ]
