"""clean against synthetic data with known truth: drops, removed.json, repairs, determinism."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import ground_truth, snapshot
from democli.checks import REGISTRY
from democli.errors import UsageError
from democli.pipeline import RunOptions
from democli.pipeline.clean import clean
from democli.pipeline.validate import validate
from democli.stages import repair
from democli.synth import make_episode, write_one
from democli.formats.writer import write_episode

RUN = RunOptions(workers=2, cache_dir=None)
ALL = ("quaternions", "resample", "trim-idle")


@pytest.fixture(scope="module")
def faulty_version(faulty_sample, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean") / "v1"
    validate(faulty_sample, out=out, run=RUN)
    return out


def _tree(folder: Path) -> dict[str, bytes]:
    return snapshot(folder)


def test_drops_exactly_the_episodes_with_errors(faulty_sample, faulty_version, tmp_path):
    before = _tree(faulty_version)
    result = clean(faulty_version, out=tmp_path / "v2", repairs=ALL, run=RUN)
    truth = ground_truth(faulty_sample)
    # Dropped frames (T103, an error) are what the control resample repairs: those episodes stay.
    drops = sorted(f["episode"] for f in truth if f["code"] == "T103")
    errors = sorted(f["episode"] for f in truth if REGISTRY[f["code"]].severity == "error" and f["code"] != "T103")
    removed = json.loads((tmp_path / "v2" / "removed.json").read_text())
    assert removed["stage"] == "clean"
    assert [r["episode"] for r in removed["removed"]] == errors
    assert drops and sorted(result.report["clock"]["resampled"]) == sorted(
        f["episode"] for f in truth if f["code"] in ("T102", "T103")
    )
    by_episode = {f["episode"]: f["code"] for f in truth}
    for r in removed["removed"]:
        assert set(r) == {"episode", "reason", "codes", "message", "kept", "distance", "score", "metrics"}
        assert r["reason"] == "finding" and r["kept"] is None and r["distance"] is None
        assert by_episode[r["episode"]] in r["codes"]
        assert by_episode[r["episode"]] in r["message"]
    manifest = json.loads((tmp_path / "v2" / "dataset.json").read_text())
    ids = [e["id"] for e in manifest["episodes"]]
    assert set(ids).isdisjoint(errors) and len(ids) == 60 - len(errors)
    assert manifest["stage"]["options"] == {"drop_on": "error", "repair": list(ALL), "max_bridge_s": None}
    assert result.checks == "reused"
    assert _tree(faulty_version) == before  # the input is byte-identical afterwards
    # The denormalised quaternion (a warning) was repaired, not dropped, and is now unit norm.
    v104 = next(f["episode"] for f in truth if f["code"] == "V104")
    assert "quaternions" in result.report["repaired"][v104]
    with h5py.File(tmp_path / "v2" / "episodes" / f"{v104}.h5") as f:
        q = f["observations/ee_pose"][:, 3:7].astype(np.float64)
    assert np.abs(np.linalg.norm(q, axis=1) - 1).max() < 1e-5
    # Repaired episodes are new files whose manifest hash is their own content.
    from democli.version import file_hash

    for e in manifest["episodes"]:
        assert file_hash(tmp_path / "v2" / e["source"]["path"]) == e["hash"]


def test_rerun_gives_identical_bytes_with_any_worker_count(faulty_version, tmp_path):
    clean(faulty_version, out=tmp_path / "a", repairs=ALL, run=RUN)
    clean(faulty_version, out=tmp_path / "b", repairs=ALL, run=RunOptions(workers=1, cache_dir=None))
    a, b = _tree(tmp_path / "a"), _tree(tmp_path / "b")
    assert a == b


def test_drop_on_warning_and_stale_report_is_rerun(faulty_sample, faulty_version, tmp_path):
    result = clean(faulty_version, out=tmp_path / "w", drop_on="warning", run=RUN)
    truth = ground_truth(faulty_sample)
    flagged = sorted(f["episode"] for f in truth)
    assert [r["episode"] for r in result.removed] == flagged
    # A report-only run on raw data re-runs the checks and writes nothing.
    report_only = clean(faulty_sample, run=RUN)
    assert report_only.checks == "rerun" and report_only.out is None
    assert [r["episode"] for r in report_only.removed] == sorted(
        f["episode"] for f in truth if REGISTRY[f["code"]].severity == "error"
    )


def test_unknown_repair_and_raw_input_with_out_are_refused(faulty_sample, faulty_version, tmp_path):
    with pytest.raises(UsageError, match="unknown repair"):
        clean(faulty_version, out=tmp_path / "x", repairs=("smooth",), run=RUN)
    with pytest.raises(UsageError, match="needs a version folder"):
        clean(faulty_sample, out=tmp_path / "y", run=RUN)


def test_resample_reports_the_injected_worst_discrepancy(tmp_path):
    """A 30 Hz stream with +-15 ms jitter against the 10 Hz clock: the worst distance from a
    tick to the sample the value leans on is the largest jitter of the samples at the ticks."""
    rng = np.random.default_rng(4)
    raw = tmp_path / "raw"
    raw.mkdir()
    write_one(raw, 3, 0)
    (raw / "contract.yaml").write_bytes(
        (Path(__file__).parent.parent / "contracts" / "tabletop-pick-place.yaml").read_bytes()
    )
    episode, _ = make_episode(3, 0)
    ticks = episode.timestamps
    nominal = ticks[0] + np.arange(3 * (len(ticks) - 1) + 1) / 30.0
    jitter = rng.uniform(-0.015, 0.015, len(nominal))
    stamps = nominal + jitter
    signal = np.stack([np.sin(stamps), np.cos(stamps)], axis=1).astype(np.float32)
    write_episode(
        raw / "episode_000000.h5",
        timestamps=ticks,
        observations=episode.observations,
        actions=episode.actions,
        metadata=episode.metadata,
        observation_timestamps=episode.observation_timestamps,
        raw={"wrist_force": episode.raw["wrist_force"], "sensor30": (signal, stamps)},
    )
    v1 = tmp_path / "v1"
    validate(raw, out=v1, run=RUN)
    result = clean(v1, out=tmp_path / "v2", repairs=("resample",), run=RUN)
    account = result.report["repaired"]["episode_000000"]["resample"]["sensor30"]
    expected = np.abs(stamps[:, None] - ticks[None, :]).min(axis=0).max() * 1000
    assert account["kind"] == "continuous"
    assert account["worst_discrepancy_ms"] == pytest.approx(expected, abs=0.01)
    assert 10.0 < account["worst_discrepancy_ms"] <= 15.0 + 2.5  # the tick clock jitters too
    with h5py.File(tmp_path / "v2" / "episodes" / "episode_000000.h5") as f:
        values = f["observations/sensor30"][()]
        assert "raw/sensor30" not in f
    assert values.shape == (len(ticks), 2)
    # Linear interpolation of a smooth signal; the end ticks may lie outside the stream (held).
    assert np.abs(values[1:-1, 0] - np.sin(ticks[1:-1])).max() < 2e-3


def test_repair_functions():
    q = np.tile(np.array([[0.0, 0.0, 0.0, 1.0]], dtype=np.float32), (5, 1))
    q[1] *= 1.03
    q[3] *= 1.5
    fixed, account = repair.renormalize_quaternions(q, 0, 4, 0.1)
    assert account == {"frames": 1, "max_deviation": pytest.approx(0.03, abs=1e-6), "beyond_tolerance": 1}
    assert np.allclose(fixed[1], [0, 0, 0, 1]) and np.allclose(fixed[3], q[3])
    assert repair.idle_ends(np.array([1, 1, 1, 0, 0, 1, 1], dtype=bool)) == (2, 1)
    assert repair.idle_ends(np.ones(4, dtype=bool)) == (0, 0)
    # Images take the nearest earlier frame, never a future one.
    frames = np.arange(4, dtype=np.uint8)[:, None, None, None] * np.ones((4, 2, 2, 3), dtype=np.uint8)
    values, source, account = repair.resample_stream(
        np.array([0.0, 0.1, 0.2, 0.3]), frames, np.array([0.05, 0.19, 0.3])
    )
    assert values[:, 0, 0, 0].tolist() == [0, 1, 3] and account["kind"] == "image"
    assert account["worst_discrepancy_ms"] == pytest.approx(90.0)
    # Quaternions are interpolated on the sphere: halfway between identity and 90 deg about z.
    quats = np.array([[0, 0, 0, 1], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)]], dtype=np.float32)
    values, _, account = repair.resample_stream(np.array([0.0, 1.0]), quats, np.array([0.5]))
    assert account["kind"] == "quaternion"
    assert np.allclose(values[0], [0, 0, np.sin(np.pi / 8), np.cos(np.pi / 8)], atol=1e-6)


def test_float64_stored_for_a_declared_float32_is_cast_or_dropped(tmp_path):
    """S103 on float64 joint positions: dropped without a repair, kept with --repair cast, which
    records the largest rounding; nothing else is flagged or changed."""
    raw = tmp_path / "raw"
    raw.mkdir()
    for i in range(3):
        write_one(raw, 3, i)
    (raw / "contract.yaml").write_bytes(
        (Path(__file__).parent.parent / "contracts" / "tabletop-pick-place.yaml").read_bytes()
    )
    episode, _ = make_episode(3, 1)
    wide = episode.observations["joint_positions"].astype(np.float64) + 1e-9
    write_episode(
        raw / "episode_000001.h5",
        timestamps=episode.timestamps,
        observations={**episode.observations, "joint_positions": wide},
        actions=episode.actions,
        metadata=episode.metadata,
        observation_timestamps=episode.observation_timestamps,
        raw=episode.raw,
    )
    v1 = tmp_path / "v1"
    report = validate(raw, out=v1, run=RUN).report
    assert [(f["code"], f["episode"]) for f in report["findings"]] == [("S103", "episode_000001")]
    assert [r["episode"] for r in clean(v1, run=RUN).removed] == ["episode_000001"]
    result = clean(v1, out=tmp_path / "v2", repairs=("cast",), run=RUN)
    assert result.removed == []
    cast = result.report["repaired"]["episode_000001"]["cast"]["observations/joint_positions"]
    expected = float(np.abs(wide.astype(np.float32).astype(np.float64) - wide).max())
    assert cast == {"from": "float64", "to": "float32", "max_rounding": expected}
    again = validate(tmp_path / "v2", run=RUN).report
    assert again["findings"] == []


def test_dataset_level_errors_are_counted_and_clean_says_what_it_did(tmp_path):
    """A stray unreadable parquet file in a real LeRobot sample: F101 with no episode. The report
    counts it (the summary does not say a bare "0 with errors"), and clean names its policy."""
    import shutil

    from conftest import shared_data
    from democli.infer import infer_contract
    from democli.report import summary_line

    sample = tmp_path / "reachy2"
    shutil.copytree(shared_data("lerobot/reachy2_apple_storage_v30"), sample)
    contract = tmp_path / "c.yaml"
    contract.write_text(infer_contract(sample).text)
    stray = next((sample / "data").rglob("*.parquet")).parent / "file-999.parquet"
    stray.write_bytes(b"not a parquet file")
    report = validate(sample, contract=contract, out=tmp_path / "v1", run=RUN).report
    f101 = [f for f in report["findings"] if f["code"] == "F101"]
    assert len(f101) == 1 and f101[0]["episode"] is None
    assert report["episodes"]["dataset_errors"] == sum(
        1 for f in report["findings"] if f["episode"] is None and f["severity"] == "error"
    )
    assert report["episodes"]["dataset_errors"] >= 1
    line = summary_line(report)
    assert f"({report['episodes']['dataset_errors']} dataset-level errors" in line
    cleaned = clean(tmp_path / "v1", run=RUN).report
    actions = {d["code"]: d["action"] for d in cleaned["dataset_errors"]}
    assert actions["F101"].startswith("not carried")


def _cameras(path: Path) -> dict[str, tuple[np.ndarray, list[bytes], int]]:
    """Each colour camera of an episode file: (frames, each frame's stored chunk, gzip level)."""
    out = {}
    with h5py.File(path) as f:
        for name, ds in f["observations"].items():
            if ds.dtype == np.uint8 and ds.ndim == 4:
                chunks = [ds.id.read_direct_chunk((i, 0, 0, 0))[1] for i in range(len(ds))]
                out[name] = (ds[()], chunks, ds.compression_opts)
    return out


def test_repairs_copy_camera_frames_as_stored_and_pick_the_right_ones(faulty_version, tmp_path, monkeypatch):
    """clean's rewrite keeps each camera frame it keeps as the very chunk the source stored (no
    decoding, no compressing again), picked as the resample says: on an episode whose control
    clock is resampled, frame k of the output is the source frame nearest tick k; elsewhere the
    frames are the source's. A camera stored another way (gzip level 1 here) is decoded and
    written as the writer writes, to the same pixels."""
    from democli.contract import load_contract
    from democli.formats.episode import EpisodeRef
    from democli.stages.clean import RepairContext, repair_episode

    src = faulty_version / "episodes"
    result = clean(faulty_version, out=tmp_path / "v2", repairs=("resample",), run=RUN)
    repaired = result.report["repaired"]
    control = sorted(e for e, r in repaired.items() if "control" in r.get("resample", {}))
    assert control and len(repaired) > len(control)
    for eid in sorted(repaired)[:6] + control[:3]:
        before, after = _cameras(src / f"{eid}.h5"), _cameras(tmp_path / "v2" / "episodes" / f"{eid}.h5")
        assert before and set(after) == set(before)
        if eid in control:
            with h5py.File(src / f"{eid}.h5") as f:
                ts = f["timestamps"][()]
            with h5py.File(tmp_path / "v2" / "episodes" / f"{eid}.h5") as f:
                ticks = f["timestamps"][()]
            pick = repair.resample_key(ts, np.arange(len(ts)), ticks, "nearest")
        else:
            pick = np.arange(len(next(iter(before.values()))[0]))
        for name, (frames, chunks, _level) in before.items():
            assert np.array_equal(after[name][0], frames[pick]), (eid, name)
            assert after[name][1] == [chunks[i] for i in pick], (eid, name)

    # In a worker's place: the episodes stored as the writer stores them are rewritten without
    # decoding one frame.
    from democli.formats.writer import StoredFrames

    def decoded(*_args, **_kwargs):
        raise AssertionError("a frame was decoded")

    scratch = tmp_path / "scratch"
    scratch.mkdir()
    ctx = RepairContext(
        str(faulty_version), load_contract(faulty_version / "contract.yaml"), ("resample",), str(scratch)
    )
    with monkeypatch.context() as m:
        m.setattr(StoredFrames, "__array__", decoded)
        for eid in control[:1] + sorted(repaired)[:1]:
            res = repair_episode(ctx, EpisodeRef(eid, f"episodes/{eid}.h5"))
            got, want = _cameras(scratch / res["file"]["name"]), _cameras(tmp_path / "v2" / "episodes" / f"{eid}.h5")
            assert set(got) == set(want) and all(got[k][1] == want[k][1] for k in want)

    # One camera stored at gzip level 1: not the writer's storage, so decoded and written anew,
    # to the same pixels and chunks as the copy above.
    eid = sorted(repaired)[0]
    alt = tmp_path / "alt"
    (alt / "episodes").mkdir(parents=True)
    (alt / "scratch").mkdir()
    name = sorted(_cameras(src / f"{eid}.h5"))[0]
    with h5py.File(src / f"{eid}.h5") as f, h5py.File(alt / "episodes" / f"{eid}.h5", "w") as g:
        for key in f:
            f.copy(key, g)
        for key, value in f.attrs.items():
            g.attrs[key] = value
        frames = g[f"observations/{name}"][()]
        del g[f"observations/{name}"]
        g.create_dataset(
            f"observations/{name}", data=frames, chunks=(1, *frames.shape[1:]), compression="gzip", compression_opts=1
        )
    assert _cameras(alt / "episodes" / f"{eid}.h5")[name][2] == 1
    ctx = RepairContext(
        str(alt), load_contract(faulty_version / "contract.yaml"), ("resample",), str(alt / "scratch"), None
    )
    res = repair_episode(ctx, EpisodeRef(eid, f"episodes/{eid}.h5"))
    rewritten = _cameras(alt / "scratch" / res["file"]["name"])[name]
    reference = _cameras(tmp_path / "v2" / "episodes" / f"{eid}.h5")[name]
    assert rewritten[2] == 4 and np.array_equal(rewritten[0], reference[0]) and rewritten[1] == reference[1]
