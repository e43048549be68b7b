"""validate as a library: known truth from synth, determinism, the cache, crash safety."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from democli.pipeline import RunOptions
from democli.pipeline.validate import validate
from democli.synth import write_one

from conftest import ROOT, copy_tree, ground_truth, shared_data, snapshot


def run_opts(**kw) -> RunOptions:
    return RunOptions(**{"workers": 2, "cache_dir": None, **kw})


def test_clean_sample_has_no_findings(clean_sample):
    report = validate(clean_sample, run=run_opts()).report
    assert report["episodes"] == {
        "checked": 50,
        "with_errors": 0,
        "with_warnings": 0,
        "dataset_errors": 0,
        "dataset_warnings": 0,
        "kept": 50,
        "removed": {},
    }
    assert report["findings"] == []


def test_every_injected_fault_found_and_nothing_else(faulty_sample):
    report = validate(faulty_sample, run=run_opts()).report
    truth = {f["episode"]: f for f in ground_truth(faulty_sample)}
    assert len(truth) == 25  # every fault kind once
    found: dict[str, list[dict]] = {}
    for f in report["findings"]:
        found.setdefault(f["episode"], []).append(f)
    assert set(found) == set(truth), "findings on clean episodes, or faults missed"
    for episode, fault in truth.items():
        [got] = found[episode]
        assert (got["code"], got["key"]) == (fault["code"], fault["key"]), (episode, fault["kind"])
        assert got["code"][0] == fault["code"][0]
        if fault["frames"] is not None:
            assert all(abs(a - b) <= fault["tolerance"] for a, b in zip(got["frames"], fault["frames"]))


def test_version_bytes_identical_across_runs_and_worker_counts(tmp_path, faulty_sample):
    outs = []
    for i, workers in enumerate((1, 2, 2)):
        out = tmp_path / f"v{i}"
        validate(faulty_sample, out=out, run=run_opts(workers=workers))
        outs.append(out)
    for name in ("dataset.json", "reports/validate.json", "contract.yaml"):
        first = (outs[0] / name).read_bytes()
        assert all((o / name).read_bytes() == first for o in outs[1:]), name
    manifest = json.loads((outs[0] / "dataset.json").read_text())
    assert manifest["format"] == 1 and manifest["parent"] is None
    assert manifest["stage"] == {
        "command": "validate",
        "democli": "0.1.0",
        "options": {"deep": False, "ignore": [], "input_format": "canonical", "select": []},
    }
    assert [e["id"] for e in manifest["episodes"]] == sorted(e["id"] for e in manifest["episodes"])
    assert set(manifest["sidecars"]) == {"contract.yaml", "reports/validate.json"}
    text = (outs[0] / "dataset.json").read_text() + (outs[0] / "reports/validate.json").read_text()
    assert str(tmp_path) not in text and str(faulty_sample) not in text


def test_version_episodes_are_links_not_copies(tmp_path, clean_sample):
    out = tmp_path / "v1"
    validate(clean_sample, out=out, run=run_opts())
    src = clean_sample / "episode_000003.h5"
    dst = out / "episodes" / "episode_000003.h5"
    assert os.stat(src).st_ino == os.stat(dst).st_ino or dst.is_symlink()


def test_a_version_validates_again_with_its_parent_recorded(tmp_path, clean_sample):
    v1 = tmp_path / "v1"
    validate(clean_sample, out=v1, run=run_opts())
    v2 = tmp_path / "v2"
    result = validate(v1, out=v2, run=run_opts())
    assert result.input_format == "version"
    manifest = json.loads((v2 / "dataset.json").read_text())
    assert manifest["parent"]["path"] == "../v1"
    assert len(manifest["episodes"]) == 50


def test_cache_reads_only_new_episodes(tmp_path, clean_sample):
    data = copy_tree(clean_sample, tmp_path / "data")
    cache = tmp_path / "cache"
    first = validate(data, run=run_opts(cache_dir=cache))
    assert first.cached == 0
    for index in (50, 51):
        write_one(data, 99, index)
    second = validate(data, run=run_opts(cache_dir=cache))
    assert second.episodes == 52 and second.cached == 50
    assert second.report["findings"] == first.report["findings"]
    # A file rewritten with new content is read again, not trusted from the cache...
    write_one(data, 123, 0)
    third = validate(data, run=run_opts(cache_dir=cache))
    assert third.cached == 51
    # ...while content already seen under another name is a cache hit (content-addressed).
    shutil.copy(data / "episode_000051.h5", data / "episode_000001.h5")
    assert validate(data, run=run_opts(cache_dir=cache)).cached == 52


def test_outside_symlinks_followed_only_when_asked(tmp_path, clean_sample):
    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(clean_sample / "contract.yaml", data)
    shutil.copy(clean_sample / "episode_000000.h5", data)
    os.symlink(clean_sample / "episode_000001.h5", data / "episode_000001.h5")
    report = validate(data, run=run_opts()).report
    assert [(f["code"], f["episode"]) for f in report["findings"]] == [("F108", "episode_000001")]
    assert validate(data, follow_symlinks=True, run=run_opts()).report["findings"] == []


def test_robosuite_raw_demo_named_not_crashed():
    path = shared_data("robosuite/lift_panda_v1.hdf5")
    from democli.errors import InputError

    with pytest.raises(InputError, match="robosuite raw demonstration file .* not robomimic's layout"):
        validate(path, run=run_opts())


SIGKILL_SCRIPT = """
import sys, time
from pathlib import Path
import democli.version as version
original = version.VersionWriter.commit
def slow_commit(self, manifest):
    print("COMMITTING", flush=True)
    time.sleep(30)
    original(self, manifest)
version.VersionWriter.commit = slow_commit
from democli.pipeline import RunOptions
from democli.pipeline.validate import validate
validate(Path(sys.argv[1]), out=Path(sys.argv[2]), run=RunOptions(workers=2, cache_dir=None))
"""


def test_sigkill_during_validate_leaves_no_out_and_input_untouched(tmp_path, clean_sample):
    data = copy_tree(clean_sample, tmp_path / "data")
    before = snapshot(data)
    out = tmp_path / "v1"
    env = {**os.environ, "PYTHONPATH": f"{ROOT / 'src'}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.Popen(
        [sys.executable, "-c", SIGKILL_SCRIPT, str(data), str(out)], stdout=subprocess.PIPE, env=env
    )
    assert proc.stdout.readline().strip() == b"COMMITTING"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not out.exists()
    assert snapshot(data) == before
    result = validate(data, out=out, run=run_opts())
    assert (out / "dataset.json").is_file() and result.episodes == 50
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".v1.")]
    assert snapshot(data) == before


def test_sigkill_mid_map_leaves_no_worker(tmp_path, clean_sample):
    psutil = pytest.importorskip("psutil")
    env = {**os.environ, "PYTHONPATH": f"{ROOT / 'src'}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "democli",
            "validate",
            str(clean_sample),
            "-o",
            str(tmp_path / "v1"),
            "--workers",
            "2",
            "--no-cache",
            "--deep",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 20
    children = []
    while time.time() < deadline and len(children) < 2:
        children = psutil.Process(proc.pid).children(recursive=True)
        time.sleep(0.05)
    assert children, "no workers started"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    gone, alive = psutil.wait_procs(children, timeout=5)
    assert not alive
    assert not (tmp_path / "v1").exists()


def test_a_different_contract_needs_new_contract(tmp_path, clean_sample):
    from democli.errors import UsageError

    v1 = tmp_path / "v1"
    validate(clean_sample, out=v1, run=run_opts())
    other = tmp_path / "other.yaml"
    other.write_text((clean_sample / "contract.yaml").read_text().replace("max_jerk: 50.0", "max_jerk: 40.0"))
    with pytest.raises(
        UsageError,
        match="differs from the contract recorded in .*v1 "
        r"\(tabletop-pick-place 1.0.0\)",
    ):
        validate(v1, contract=other, run=run_opts())
    assert validate(v1, contract=other, new_contract=True, run=run_opts()).report["findings"] == []


def test_against_reports_copies_of_existing_episodes(tmp_path, clean_sample):
    version = tmp_path / "v1"
    validate(clean_sample, out=version, run=run_opts())
    batch = tmp_path / "batch"
    batch.mkdir()
    for index in (70, 71, 72):
        write_one(batch, 5, index)
    shutil.copy(clean_sample / "episode_000009.h5", batch / "episode_000090.h5")
    report = validate(batch, against=version, run=run_opts()).report  # no contract.yaml in the batch
    assert [(f["code"], f["episode"]) for f in report["findings"]] == [("Q304", "episode_000090")]
    assert "episode_000009" in report["findings"][0]["message"]


def test_report_only_run_skips_hashes_and_reports_the_same(tmp_path, faulty_sample):
    plain = validate(faulty_sample, run=run_opts())
    hashed = validate(faulty_sample, hashes=True, run=run_opts())
    cached = validate(faulty_sample, run=run_opts(cache_dir=tmp_path / "cache"))
    assert json.dumps(plain.report, sort_keys=True) == json.dumps(hashed.report, sort_keys=True)
    assert json.dumps(plain.report, sort_keys=True) == json.dumps(cached.report, sort_keys=True)
    assert plain.episode_facts and all(f["hash"] is None for f in plain.episode_facts)
    without = [{k: f[k] for k in ("id", "frames", "bytes")} for f in plain.episode_facts]
    assert without == [{k: f[k] for k in ("id", "frames", "bytes")} for f in hashed.episode_facts]
    validate(faulty_sample, out=tmp_path / "v1", run=run_opts())
    manifest = json.loads((tmp_path / "v1" / "dataset.json").read_text())["episodes"]
    recorded = {e["id"]: e["hash"] for e in manifest}
    assert all(h and h.startswith("xxh3_128:") for h in recorded.values())
    assert {f["id"]: f["hash"] for f in hashed.episode_facts} == recorded
    assert {f["id"]: f["hash"] for f in cached.episode_facts} == recorded


def test_append_without_a_cache_still_records_hashes(tmp_path):
    from democli.pipeline.append import append
    from democli.synth import synthesize
    from democli.version import file_hash

    run = run_opts(workers=0)
    synthesize(tmp_path / "raw", episodes=3, seed=5, faults="none")
    synthesize(tmp_path / "batch", episodes=2, seed=6, faults="none")
    validate(tmp_path / "raw", out=tmp_path / "v1", run=run)
    result = append(tmp_path / "v1", tmp_path / "batch", out=tmp_path / "v2", id_prefix="b__", run=run)
    manifest = {e["id"]: e for e in json.loads((tmp_path / "v2" / "dataset.json").read_text())["episodes"]}
    for new_id in result.added:
        path = tmp_path / "batch" / f"{new_id.removeprefix('b__')}.h5"
        assert manifest[new_id]["hash"] == file_hash(path)


def test_what_rules_share_is_computed_once_and_alike(faulty_sample):
    """The jerk and idle rules share one resampling of each position, and T103/T109/T110 one clock
    verdict whose medians are taken by finite_median: on every faulty episode (jitter, drops, spikes,
    idle stretches, other clocks) and the real LeRobot sample's clocks, each shared result is bit for
    bit what the rule computed on its own before, and the verdict is computed once."""
    import numpy as np

    from democli.checks import REGISTRY, EpisodeView, smoothing, timing
    from democli.contract import load_contract
    from democli.formats import open_input

    contract = load_contract(faulty_sample / "contract.yaml")
    inp = open_input(faulty_sample)
    compared = 0
    for ref in inp.refs:
        try:
            episode = inp.open(ref, contract)
        except Exception:
            continue  # the unreadable files are F101's
        with episode:
            view = EpisodeView(episode, contract)
            ts = view.clean_timestamps
            if ts is None or len(ts) < 5:
                continue
            steps = np.diff(ts)
            offset = ts - np.arange(len(ts)) / contract.control_hz
            assert smoothing.finite_median(steps) == np.median(steps)
            assert smoothing.finite_median(offset) == np.median(offset)
            for path, pos in view.positions():
                if not np.isfinite(pos).all():
                    continue
                shared = view.on_grid(path, pos)
                assert shared is view.on_grid(path, pos) and not shared.flags.writeable
                alone = smoothing.jerk_magnitude(ts, pos, view.grid)
                assert smoothing.jerk_magnitude(ts, pos, view.grid, shared).tobytes() == alone.tobytes()
                alone = smoothing.speed(ts, pos, grid=view.grid)
                assert smoothing.speed(ts, pos, grid=view.grid, resampled=shared).tobytes() == alone.tobytes()
                compared += 1
            fresh = EpisodeView(episode, contract)
            calls = []
            real = timing.clock_verdict
            timing.clock_verdict = lambda *a, calls=calls, real=real: calls.append(a) or real(*a)
            try:
                for code in ("T103", "T109", "T110"):
                    list(REGISTRY[code].func(fresh))
            finally:
                timing.clock_verdict = real
            assert len(calls) == 1
            assert timing._verdict(fresh) == real(ts, contract.control_hz, contract.max_gap_periods)
    assert compared >= 40
    real_clock = open_input(shared_data("lerobot/reachy2_apple_storage_v30"))
    for ref in real_clock.refs:
        with real_clock.open(ref) as episode:
            ts = np.asarray(episode.read("timestamps"), dtype=np.float64)
            steps = np.diff(ts)
            assert smoothing.finite_median(steps) == np.median(steps)


def test_a_clock_that_is_not_numbers_is_f105_not_a_crash(tmp_path, clean_sample):
    """A raw stream's timestamps stored as HDF5 object references (a damaged or foreign file, found
    by fuzz_canonical) read as no clock: F105 names the array; no rule crashes on it."""
    import h5py

    folder = copy_tree(clean_sample, tmp_path / "raw")
    target = folder / "episode_000004.h5"
    with h5py.File(target, "a") as f:
        stamps = f["raw/wrist_force/timestamps"]
        n = stamps.shape[0]
        del f["raw/wrist_force/timestamps"]
        refs = f.create_dataset("raw/wrist_force/timestamps", (n,), dtype=h5py.ref_dtype)
        refs[:] = [f["actions"].ref] * n
    report = validate(folder, run=RunOptions(workers=0, cache_dir=None)).report
    got = {(f["episode"], f["code"], f["key"]) for f in report["findings"]}
    assert ("episode_000004", "F105", "raw/wrist_force/timestamps") in got
    assert {e for e, _c, _k in got} == {"episode_000004"}, got


def test_a_clock_with_a_gap_of_billions_of_steps_is_a_gap_not_a_crash(tmp_path, clean_sample):
    """One timestamp garbled to 10^12 s (found by fuzz_canonical): the smoothing grid of the jerk
    and idle rules would need 3×10^13 points (numpy: "Maximum allowed size exceeded"); the clock is
    left to the timing rules, which report the gap on that episode alone."""
    import h5py

    folder = copy_tree(clean_sample, tmp_path / "raw")
    target = folder / "episode_000004.h5"
    with h5py.File(target, "a") as f:
        stamps = f["timestamps"][:]
        stamps[-1] = 1e12
        f["timestamps"][:] = stamps
    report = validate(folder, run=RunOptions(workers=0, cache_dir=None)).report
    got = {(f["episode"], f["code"]) for f in report["findings"]}
    assert {e for e, _c in got} == {"episode_000004"}, got
    assert not any(c == "F106" for _e, c in got), got
    assert any(c.startswith("T") for _e, c in got), got


def _reachy_report(tmp_path, monkeypatch, window_rows, runs=True, workers=1):
    """validate's JSON report of the real LeRobot v3.0 sample (three episodes of 299-300 frames in
    one data file) with its map units cut at ``window_rows`` rows (or one episode a unit)."""
    import dataclasses

    import democli.formats.lerobot as lerobot
    from democli.formats import READERS, units
    from democli.infer import infer_contract

    path = shared_data("lerobot/reachy2_apple_storage_v30")
    draft = tmp_path / "draft.yaml"
    draft.write_text(infer_contract(path).text)
    monkeypatch.setattr(lerobot, "WINDOW_ROWS", window_rows)
    if not runs:
        monkeypatch.setitem(READERS, "lerobot", dataclasses.replace(READERS["lerobot"], runs=None))
    result = validate(path, contract=draft, run=run_opts(workers=workers))
    from democli.formats import open_input

    inp = open_input(path)
    cut = [[r.id for r in u] for u in units(inp.refs, inp.root)]
    return json.dumps(result.report, sort_keys=True), cut


def test_lerobot_episodes_of_one_data_file_are_mapped_in_runs_with_the_same_report(tmp_path, monkeypatch):
    ids = ["episode_000000", "episode_000001", "episode_000002"]
    whole, cut = _reachy_report(tmp_path, monkeypatch, 1 << 14)
    assert cut == [ids]  # 899 rows: one window, one unit
    split, cut = _reachy_report(tmp_path, monkeypatch, 600)
    assert cut == [ids[:2], ids[2:]]  # 299 + 300 rows fit 600; the third starts the next run
    alone, cut = _reachy_report(tmp_path, monkeypatch, 1 << 14, runs=False, workers=0)
    assert cut == [[i] for i in ids]
    assert whole == split == alone
    assert '"F2' in whole  # the sample's known defects (its totals and splits) are still named


def test_a_small_input_is_mapped_on_one_worker_under_the_same_limits(tmp_path):
    from democli.formats.episode import EpisodeRef
    from democli.pipeline import pool_size

    (tmp_path / "a.h5").write_bytes(b"x" * 1000)
    (tmp_path / "b.h5").write_bytes(b"x" * 3000)
    refs = [EpisodeRef("a", "a.h5"), EpisodeRef("b", "b.h5")]
    root = str(tmp_path)
    assert pool_size(2, refs, root, 16 << 20) == 1  # 4 kB: one worker repays nothing more
    assert pool_size(0, refs, root, 16 << 20) == 0  # -j 0 alone runs in-process
    assert pool_size(4, refs, root, None) == 2  # a stage that states no cost: the workers asked (<= items)
    assert pool_size(4, ["not an episode"] * 3, root, 1000) == 3  # nothing to weigh
    assert pool_size(8, refs, root, 1000) == 2  # no more workers than items
    assert pool_size(2, [(refs[0], refs[0])], root, 1000) == 1  # one unit of one file
    assert pool_size(4, refs, root, 2000) == 2  # 4 kB at 2 kB a worker
    assert pool_size(4, refs, root, 3000) == 1
