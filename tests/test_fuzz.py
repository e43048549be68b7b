"""Property-based fuzzing: mutated contracts and episode files give findings or errors, never a crash."""

from __future__ import annotations

import shutil

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from democli.contract import parse_contract
from democli.errors import DemocliError
from democli.pipeline import RunOptions
from democli.pipeline.validate import validate

from conftest import CONTRACT

LINES = CONTRACT.read_text().splitlines(keepends=True)


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_mutated_contracts_parse_or_raise_contract_errors(data):
    lines = list(LINES)
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(lines) - 1))
        op = data.draw(st.sampled_from(["drop", "dup", "garble", "swap"]))
        if op == "drop":
            lines.pop(i)
        elif op == "dup":
            lines.insert(i, lines[i])
        elif op == "swap":
            j = data.draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        else:
            pos = data.draw(st.integers(0, max(0, len(lines[i]) - 1)))
            junk = data.draw(st.text(alphabet="{}[]:,&*!|>-'\"#\t 0123abc", min_size=1, max_size=4))
            lines[i] = lines[i][:pos] + junk + lines[i][pos:]
        if not lines:
            lines = ["x: 1\n"]
    try:
        parse_contract("".join(lines), "fuzz.yaml")
    except DemocliError as exc:
        assert str(exc).startswith("fuzz.yaml")


@pytest.mark.slow
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_episode_files_never_crash_validate(data, tmp_path_factory, clean_sample):
    folder = tmp_path_factory.mktemp("fuzz")
    shutil.copy(clean_sample / "contract.yaml", folder)
    target = folder / "episode.h5"
    raw = bytearray((clean_sample / "episode_000002.h5").read_bytes())
    if data.draw(st.booleans()):
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    for _ in range(data.draw(st.integers(1, 40))):
        if raw:
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    target.write_bytes(bytes(raw))
    # Isolated worker with limits: a mutation that crashes HDF5 must become F106, not kill the run.
    report = validate(folder, run=RunOptions(workers=1, cache_dir=None, max_memory_mb=1024, timeout_s=20)).report
    assert report["episodes"]["checked"] == 1
    for f in report["findings"]:
        assert set(f) == {"code", "severity", "episode", "key", "frames", "message"}


# -- LeRobot parquet + info.json, RLDS TFRecord shards -------------------------------------------
# Each example damages a copy of a real sample and runs the real command line: democli either
# processes it (exit 0 or 1) or stops with a clear error (exit 2); an uncaught exception would be
# "internal error" (the app's last resort), which fails the test.

import json
import struct

from typer.testing import CliRunner

from democli.cli.app import app
from democli.formats.tfrecord import masked_crc

from conftest import shared_data

FUZZ = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def run_validate(folder, contract):
    r = CliRunner().invoke(
        app, ["validate", str(folder), "--contract", str(contract), "-j", "0", "--report-format", "json"]
    )
    # CliRunner calls the app itself, not main(): an uncaught exception shows up here.
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert r.exit_code in (0, 1, 2), (r.exit_code, r.output)
    if r.exit_code == 2:
        assert r.output.startswith("Error: ") or "\nError: " in r.output, r.output
    return r


def lerobot_samples(base):
    """Small copies of both real LeRobot samples: v3.0 as it is, v2.1 cut to its first 3 episodes."""
    from democli.infer import infer_contract

    v3 = base / "v30"
    shutil.copytree(shared_data("lerobot/reachy2_apple_storage_v30"), v3)
    v21 = base / "v21"
    src = shared_data("lerobot/unitree_g1_inspire_v21")
    shutil.copytree(src / "meta", v21 / "meta")
    (v21 / "data" / "chunk-000").mkdir(parents=True)
    frames = 0
    for i in range(3):
        shutil.copy(src / "data" / "chunk-000" / f"episode_{i:06d}.parquet", v21 / "data" / "chunk-000")
    for name in ("episodes.jsonl", "episodes_stats.jsonl"):
        lines = (v21 / "meta" / name).read_text().splitlines()[:3]
        (v21 / "meta" / name).write_text("\n".join(lines) + "\n")
        if name == "episodes.jsonl":
            frames = sum(json.loads(x)["length"] for x in lines)
    info = json.loads((v21 / "meta" / "info.json").read_text())
    info.update(total_episodes=3, total_frames=frames, total_videos=3, splits={"train": "0:3"})
    (v21 / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    for p in base.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    contracts = {}
    for name, folder in (("v30", v3), ("v21", v21)):
        contracts[name] = base / f"{name}.yaml"
        contracts[name].write_text(infer_contract(folder).text)
    return {"v30": v3, "v21": v21}, contracts


@pytest.fixture(scope="module")
def lerobot_pristine(tmp_path_factory):
    return lerobot_samples(tmp_path_factory.mktemp("lerobot"))


def fresh_copy(pristine_folder, tmp_path_factory):
    dst = tmp_path_factory.mktemp("case") / pristine_folder.name
    shutil.copytree(pristine_folder, dst)
    return dst


def parquet_files(folder):
    return sorted((folder / "data").rglob("*.parquet"))


def mutate_bytes(data, raw: bytearray) -> bytearray:
    if data.draw(st.booleans(), label="truncate"):
        raw = raw[: data.draw(st.integers(0, len(raw)), label="cut at")]
    for _ in range(data.draw(st.integers(0, 30), label="flips")):
        if raw:
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    return raw


@pytest.mark.parametrize("sample", ["v30", "v21"])
def test_the_lerobot_samples_validate_unmutated(lerobot_pristine, tmp_path_factory, sample):
    folders, contracts = lerobot_pristine
    r = run_validate(fresh_copy(folders[sample], tmp_path_factory), contracts[sample])
    assert r.exit_code in (0, 1)


@pytest.mark.slow
@FUZZ
@given(data=st.data(), sample=st.sampled_from(["v30", "v21"]))
def test_damaged_parquet_bytes_never_crash(data, sample, lerobot_pristine, tmp_path_factory):
    folders, contracts = lerobot_pristine
    folder = fresh_copy(folders[sample], tmp_path_factory)
    target = data.draw(
        st.sampled_from(parquet_files(folder) + sorted((folder / "meta").rglob("*.parquet"))), label="file"
    )
    target.write_bytes(bytes(mutate_bytes(data, bytearray(target.read_bytes()))))
    run_validate(folder, contracts[sample])


def _rewrite(table, op, column, data):
    import pyarrow as pa

    names = table.column_names
    i = names.index(column)
    if op == "drop":
        return table.remove_column(i)
    if op == "rename":
        return table.rename_columns([n + "_x" if n == column else n for n in names])
    if op == "as-string":
        return table.set_column(i, column, pa.array([str(v) for v in table.column(i).to_pylist()]))
    if op == "shorter-vectors":
        values = table.column(i).to_pylist()
        if values and isinstance(values[0], list) and len(values[0]) > 1:
            return table.set_column(i, column, pa.array([v[:-1] for v in values]))
        return table.set_column(i, column, pa.array([None] * len(values), pa.float32()))
    if op == "nulls":
        return table.set_column(i, column, pa.nulls(len(table), table.schema.field(i).type))
    if op == "rows":
        return table.slice(0, data.draw(st.integers(0, max(0, len(table) - 1)), label="keep rows"))
    raise AssertionError(op)


SCHEMA_OPS = ["drop", "rename", "as-string", "shorter-vectors", "nulls", "rows"]


@pytest.mark.slow
@FUZZ
@given(data=st.data(), sample=st.sampled_from(["v30", "v21"]), op=st.sampled_from(SCHEMA_OPS))
def test_a_parquet_schema_unlike_info_json_never_crashes(data, sample, op, lerobot_pristine, tmp_path_factory):
    import pyarrow.parquet as pq

    folders, contracts = lerobot_pristine
    folder = fresh_copy(folders[sample], tmp_path_factory)
    target = data.draw(st.sampled_from(parquet_files(folder)), label="file")
    table = pq.read_table(target)
    column = data.draw(st.sampled_from(table.column_names), label="column")
    pq.write_table(_rewrite(table, op, column, data), target)
    run_validate(folder, contracts[sample])


@pytest.mark.parametrize("sample", ["v30", "v21"])
def test_a_missing_feature_column_is_a_clear_finding(lerobot_pristine, tmp_path_factory, sample):
    """info.json declares observation.state; the parquet file does not hold it."""
    import pyarrow.parquet as pq

    folders, contracts = lerobot_pristine
    folder = fresh_copy(folders[sample], tmp_path_factory)
    for target in parquet_files(folder):
        table = pq.read_table(target)
        pq.write_table(table.remove_column(table.column_names.index("observation.state")), target)
    r = run_validate(folder, contracts[sample])
    assert r.exit_code in (1, 2)
    text = r.output if r.exit_code == 2 else json.dumps(json.loads(r.stdout)["findings"])
    assert "observation.state" in text and "info.json" in text


@pytest.mark.parametrize("sample", ["v30", "v21"])
def test_a_feature_of_another_shape_or_dtype_is_a_clear_finding(lerobot_pristine, tmp_path_factory, sample):
    import pyarrow as pa
    import pyarrow.parquet as pq

    folders, contracts = lerobot_pristine
    folder = fresh_copy(folders[sample], tmp_path_factory)
    for target in parquet_files(folder):
        table = pq.read_table(target)
        i = table.column_names.index("observation.state")
        table = table.set_column(i, "observation.state", pa.array([v[:-1] for v in table.column(i).to_pylist()]))
        pq.write_table(table, target)
    r = run_validate(folder, contracts[sample])
    f204 = [f["message"] for f in json.loads(r.stdout)["findings"] if f["code"] == "F204"]
    assert any("observation.state holds frames of shape" in m and "info.json declares" in m for m in f204), f204


def test_repro_a_string_column_where_info_json_declares_floats(lerobot_pristine, tmp_path_factory):
    import pyarrow as pa
    import pyarrow.parquet as pq

    folders, contracts = lerobot_pristine
    folder = fresh_copy(folders["v30"], tmp_path_factory)
    target = parquet_files(folder)[0]
    table = pq.read_table(target)
    i = table.column_names.index("observation.state")
    pq.write_table(table.set_column(i, "observation.state", pa.array(["[0.1, 0.2]"] * len(table))), target)
    run_validate(folder, contracts["v30"])


def test_repro_a_truncated_data_parquet_file(lerobot_pristine, tmp_path_factory):
    folders, contracts = lerobot_pristine
    folder = fresh_copy(folders["v30"], tmp_path_factory)
    target = parquet_files(folder)[0]
    target.write_bytes(target.read_bytes()[:1])
    run_validate(folder, contracts["v30"])


@pytest.mark.slow
@FUZZ
@given(data=st.data(), sample=st.sampled_from(["v30", "v21"]))
def test_a_mutated_info_json_never_crashes(data, sample, lerobot_pristine, tmp_path_factory):
    folders, contracts = lerobot_pristine
    folder = fresh_copy(folders[sample], tmp_path_factory)
    path = folder / "meta" / "info.json"
    info = json.loads(path.read_text())
    junk = st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-2, 10**12),
        st.text(max_size=8),
        st.lists(st.integers(-1, 5), max_size=3),
        st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
    )
    for _ in range(data.draw(st.integers(1, 4), label="edits")):
        keys = sorted(info) + [f"features.{k}" for k in sorted(info.get("features") or {})]
        key = data.draw(st.sampled_from(keys), label="key")
        holder, leaf = (info["features"], key.split(".", 1)[1]) if key.startswith("features.") else (info, key)
        if not isinstance(holder, dict):
            continue
        if data.draw(st.booleans(), label="delete"):
            holder.pop(leaf, None)
        else:
            holder[leaf] = data.draw(junk, label="value")
    path.write_text(json.dumps(info))
    run_validate(folder, contracts[sample])


# -- RLDS TFRecord shards -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rlds_pristine(tmp_path_factory):
    from democli.infer import infer_contract

    base = tmp_path_factory.mktemp("rlds")
    folder = base / "bridge" / "1.0.0"
    src = shared_data("rlds/bridge_debug/1.0.0")
    folder.mkdir(parents=True)
    for p in src.iterdir():
        shutil.copy(p, folder)
        (folder / p.name).chmod(0o644)
    contract = base / "bridge.yaml"
    contract.write_text(infer_contract(folder.parent).text)
    return folder.parent, contract


def frame(payload: bytes, length: int | None = None, good_crcs: bool = True) -> bytes:
    header = struct.pack("<Q", len(payload) if length is None else length)
    return (
        header
        + struct.pack("<I", masked_crc(header) if good_crcs else 0)
        + payload
        + struct.pack("<I", masked_crc(payload) if good_crcs else 0)
    )


def shards(folder):
    return sorted(folder.rglob("*.tfrecord-*"))


def test_the_rlds_sample_validates_unmutated(rlds_pristine, tmp_path_factory):
    folder, contract = rlds_pristine
    assert run_validate(fresh_copy(folder, tmp_path_factory), contract).exit_code in (0, 1)


@pytest.mark.slow
@FUZZ
@given(data=st.data())
def test_damaged_tfrecord_bytes_never_crash(data, rlds_pristine, tmp_path_factory):
    folder, contract = rlds_pristine
    folder = fresh_copy(folder, tmp_path_factory)
    target = data.draw(st.sampled_from(shards(folder)), label="shard")
    target.write_bytes(bytes(mutate_bytes(data, bytearray(target.read_bytes()))))
    run_validate(folder, contract)


@pytest.mark.parametrize(
    "damage",
    [
        "huge-length",
        "huge-length-at-end",
        "bad-length-crc",
        "bad-payload-crc",
        "cut-in-header",
        "cut-in-payload",
        "garbage-payload",
    ],
)
def test_forged_tfrecord_framing_is_a_finding_or_error(rlds_pristine, tmp_path_factory, damage):
    folder, contract = rlds_pristine
    folder = fresh_copy(folder, tmp_path_factory)
    target = shards(folder)[0]
    raw = target.read_bytes()
    first_len = struct.unpack("<Q", raw[:8])[0]
    first = raw[: 16 + first_len]
    if damage == "huge-length":  # a valid CRC over a length of 2**62: must not be allocated
        raw = frame(b"x" * 16, length=1 << 62) + raw
    elif damage == "huge-length-at-end":
        raw = raw + frame(b"", length=(1 << 40))
    elif damage == "bad-length-crc":
        raw = raw[:8] + b"\0\0\0\0" + raw[12:]
    elif damage == "bad-payload-crc":
        raw = first[:-4] + b"\0\0\0\0" + raw[len(first) :]
    elif damage == "cut-in-header":
        raw = raw + raw[:6]
    elif damage == "cut-in-payload":
        raw = raw[: len(first) + 12 + 10]
    else:  # framing intact, payload not a tf.train.Example
        raw = frame(bytes(range(256)) * 4) + raw[len(first) :]
    target.write_bytes(raw)
    r = run_validate(folder, contract)
    if r.exit_code != 2:
        findings = json.loads(r.stdout)["findings"]
        assert any(f["code"].startswith("F") for f in findings), findings


@pytest.mark.parametrize("edit", ["features-not-an-object", "no-codebase-version"])
def test_repro_info_json_of_the_wrong_shape(lerobot_pristine, tmp_path_factory, edit):
    folders, contracts = lerobot_pristine
    folder = fresh_copy(folders["v30"], tmp_path_factory)
    path = folder / "meta" / "info.json"
    info = json.loads(path.read_text())
    if edit == "features-not-an-object":
        info["features"] = 1
    else:
        del info["codebase_version"]
    path.write_text(json.dumps(info))
    run_validate(folder, contracts["v30"])


# -- the atheris harnesses under fuzz/, and the crashes they found --------------------------------

import importlib
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from conftest import ROOT

FUZZ_DIR = ROOT / "fuzz"
HARNESSES = ["canonical", "tfrecord", "lerobot", "contract", "manifest"]
# The test suite replays a fixed search: libFuzzer's seed and run count are set, so a run finds
# the same inputs on a quiet machine as under load (about 15 s each, quiet). DEMOCLI_FUZZ_SECONDS
# turns it into an open-ended search of that many seconds from a random seed (`make fuzz`).
FUZZ_SEED = 1
FUZZ_RUNS = {"canonical": 2000, "tfrecord": 300, "lerobot": 400, "contract": 2500, "manifest": 4000}
FUZZ_SECONDS = int(os.environ.get("DEMOCLI_FUZZ_SECONDS", "0"))
# Crashes found and not fixed yet, each in another developer's file (see fuzz/README.md).
OPEN_CRASHES: dict[str, str] = {}


@pytest.fixture(scope="module")
def fuzz_corpus(tmp_path_factory):
    sys.path.insert(0, str(FUZZ_DIR))
    from corpus import make_corpus

    out = make_corpus(tmp_path_factory.mktemp("fuzz-corpus"))
    os.environ["DEMOCLI_FUZZ_CORPUS"] = str(out)
    return out


def regressions():
    return sorted(
        p.relative_to(FUZZ_DIR / "regressions").as_posix() for p in (FUZZ_DIR / "regressions").rglob("*") if p.is_file()
    )


@pytest.mark.parametrize("case", regressions())
def test_fuzz_regressions_replay(case, fuzz_corpus, request):
    if case in OPEN_CRASHES:
        request.applymarker(pytest.mark.xfail(strict=True, reason=OPEN_CRASHES[case]))
    harness = importlib.import_module(f"fuzz_{case.split('/')[0]}")
    common = importlib.import_module("common")
    common.guarded(harness.one_input)((FUZZ_DIR / "regressions" / case).read_bytes())


def hangs():
    return sorted(p.relative_to(FUZZ_DIR / "hangs").as_posix() for p in (FUZZ_DIR / "hangs").rglob("*") if p.is_file())


def bounded_by_the_worker(episode_file: Path, tmp_path: Path) -> list[tuple[str, str]]:
    """Validate one episode file the way the CLI does, in a worker under a 5 s limit."""
    folder = tmp_path / "hang"
    folder.mkdir()
    shutil.copy(episode_file, folder / "episode_000000.h5")
    shutil.copy(CONTRACT, folder / "contract.yaml")
    report = validate(folder, run=RunOptions(workers=1, cache_dir=None, max_memory_mb=1024, timeout_s=5)).report
    return [(f["code"], f["message"]) for f in report["findings"]]


# Inputs on which the HDF5 C library itself never returns (atheris' in-process harness reports
# them as libFuzzer timeouts). democli cannot interrupt a C call; the worker's time limit is the
# defence, so each one must end as F106 (timeout) and the run go on.
@pytest.mark.parametrize("case", hangs())
def test_a_file_that_hangs_the_hdf5_library_is_f106_by_the_worker_time_limit(case, tmp_path):
    t0 = time.monotonic()
    findings = bounded_by_the_worker(FUZZ_DIR / "hangs" / case, tmp_path)
    assert findings == [("F106", "reading episode_000000.h5 failed: exceeded 5 s (timeout)")]
    assert time.monotonic() - t0 < 60


@pytest.mark.slow
@pytest.mark.parametrize("name", HARNESSES)
def test_atheris_harness_finds_no_crash(name, fuzz_corpus, tmp_path):
    pytest.importorskip("atheris")
    seeds = tmp_path / "corpus"
    shutil.copytree(fuzz_corpus / name, seeds)  # libFuzzer adds what it finds to this folder
    scratch = tmp_path / "scratch"  # the harness's work folders: libFuzzer exits without removing them
    scratch.mkdir()
    env = {
        **os.environ,
        "DEMOCLI_FUZZ_CORPUS": str(fuzz_corpus),
        "PYTHONPATH": str(ROOT / "src"),
        "TMPDIR": str(scratch),
    }
    r = subprocess.run(
        [
            sys.executable,
            str(FUZZ_DIR / f"fuzz_{name}.py"),
            str(seeds),
            *(
                [f"-max_total_time={FUZZ_SECONDS}"]
                if FUZZ_SECONDS
                else [f"-seed={FUZZ_SEED}", f"-runs={FUZZ_RUNS[name]}"]
            ),
            "-timeout=20",
            "-rss_limit_mb=3072",
            f"-artifact_prefix={tmp_path}/",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=(FUZZ_SECONDS or 15) * 40 + 120,  # a bound on a hung libFuzzer, never reached in a normal run
    )
    done = re.search(r"Done (\d+) runs", r.stderr)
    crashes = sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(("crash-", "oom-")))
    for hang in sorted(p for p in tmp_path.iterdir() if p.name.startswith("timeout-")):
        # An HDF5 file on which the library never returns is bounded by the worker (F106); any
        # other harness's timeout, or one the worker limit does not end, is a bug.
        if name != "canonical" or [c for c, _ in bounded_by_the_worker(hang, tmp_path / hang.name)] != ["F106"]:
            crashes.append(hang.name)
        else:
            print(
                f"fuzz_{name}: {hang.name} hangs the HDF5 library; F106 by the worker time limit "
                f"(keep it under fuzz/hangs/{name}/)"
            )
    r_ok = r.returncode == 0 or (r.returncode == 70 and "libFuzzer: timeout" in r.stderr and not crashes)
    assert r_ok and not crashes, (
        f"fuzz_{name} found {crashes}: copy it under fuzz/regressions/{name}/ and fix it\n{r.stderr[-3000:]}"
    )
    assert done or "libFuzzer: timeout" in r.stderr
    print(f"fuzz_{name}: {done[1] if done else 'stopped at a hang after some'} runs")


# -- hostile folders: links out, special files, template widths, hostile names (issue 19) ----------

PLANTS = ("link out", "dangling link", "fifo", "folder", "link to a device")


def plant(folder: Path, rel: str, how: str) -> None:
    """Put ``how`` where folder/rel was: a link to a copy of junk outside the folder (its bytes
    are not the file's, so a reader that followed it would report an unreadable file, not F108),
    a link to nothing, a FIFO with no writer, a folder, or a link to /dev/zero."""
    path = folder / rel
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif os.path.lexists(path):
        path.unlink()
    path.parent.mkdir(parents=True, exist_ok=True)
    junk = folder.parent / "outside-junk"
    junk.write_bytes(b"not this file " * 64)
    {
        "link out": lambda: path.symlink_to(junk),
        "dangling link": lambda: path.symlink_to(folder.parent / "nothing-here"),
        "fifo": lambda: os.mkfifo(path),
        "folder": path.mkdir,
        "link to a device": lambda: path.symlink_to("/dev/zero"),
    }[how]()


def lerobot_episode_files(folder: Path, sample: str) -> dict[str, list[str]]:
    """Each episode data file (and the v3.0 video) -> the episodes it serves, from the metadata."""
    if sample == "v30":
        ids = [f"episode_{i:06d}" for i in range(3)]
        return {"data/chunk-000/file-000.parquet": ids, "videos/observation.image/chunk-000/file-000.mp4": ids}
    return {p.relative_to(folder).as_posix(): [p.stem] for p in parquet_files(folder)}


def assert_hostile_outcome(r, folder, rel, how, served):
    """No traceback, exit 0/1/2, exit 2 an Error line; a link out of an episode file is F108 on
    exactly the episodes it serves, naming it, and no other finding names it."""
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert r.exit_code in (0, 1, 2), r.output
    if r.exit_code == 2:
        assert r.output.startswith("Error: ") and "Traceback" not in r.output, r.output
        return
    findings = json.loads(r.stdout)["findings"]
    if how in ("link out", "dangling link", "link to a device") and served is not None:
        f108 = sorted(f["episode"] for f in findings if f["code"] == "F108")
        assert f108 == sorted(served), (rel, how, f108)
        assert all(rel in f["message"] for f in findings if f["code"] == "F108")
        assert not [f for f in findings if f["code"] == "F101" and rel in f["message"]], findings


@pytest.mark.parametrize("how", PLANTS)
@pytest.mark.parametrize("sample", ["v30", "v21"])
def test_every_planting_at_a_lerobot_episode_file_is_f108_or_a_finding(lerobot_pristine, tmp_path_factory, sample, how):
    """The real samples with one episode file (v3.0: the data file, and the declared video) replaced
    by each planting: a link out (to junk), a dangling link and a link to /dev/zero are F108 on the
    episodes it serves; a FIFO (it blocked the listing for ever) or a folder is a finding."""
    folders, contracts = lerobot_pristine
    for rel, served in sorted(lerobot_episode_files(folders[sample], sample).items())[:2]:
        folder = fresh_copy(folders[sample], tmp_path_factory)
        plant(folder, rel, how)
        r = CliRunner().invoke(
            app,
            ["validate", str(folder), "--contract", str(contracts[sample]), "-j", "0", "--no-cache"]
            + ["--report-format", "json"],
        )
        assert_hostile_outcome(r, folder, rel, how, served)


@pytest.mark.slow
@FUZZ
@given(data=st.data(), sample=st.sampled_from(["v30", "v21", "rlds"]))
def test_hostile_plantings_and_metadata_never_crash(data, sample, lerobot_pristine, rlds_pristine, tmp_path_factory):
    """Up to three plantings at once on any file or folder of the folder (metadata included), and,
    for LeRobot, info.json templates with widths and hostile feature names: exit 0, 1 or 2, never
    an uncaught exception; a lone link out of an episode file is F108 on its episodes."""
    if sample == "rlds":
        pristine, contract = rlds_pristine
    else:
        folders, contracts = lerobot_pristine
        pristine, contract = folders[sample], contracts[sample]
    folder = fresh_copy(pristine, tmp_path_factory)
    entries = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*"))
    chosen = data.draw(st.lists(st.sampled_from(entries), min_size=1, max_size=3, unique=True), label="targets")
    hows = [data.draw(st.sampled_from(PLANTS), label=f"plant {rel}") for rel in chosen]
    edited = sample != "rlds" and data.draw(st.booleans(), label="hostile info.json") and "meta/info.json" not in chosen
    if edited:
        path = folder / "meta" / "info.json"
        info = json.loads(path.read_text())
        width = data.draw(st.sampled_from([0, 6, 32, 33, 300000000]), label="width")
        info["data_path"] = info["data_path"].replace("{episode_index:06d}", f"{{episode_index:>{width}}}")
        name = data.draw(st.sampled_from(["../../x", "a/b", "\x00", ".", "..", "ok", "x" * 300]), label="name")
        info["features"][name] = {"dtype": "float32", "shape": [1], "names": None}
        path.write_text(json.dumps(info))
    for rel, how in sorted(zip(chosen, hows), key=lambda x: -len(x[0])):  # deepest first
        if os.path.lexists(folder / rel):
            plant(folder, rel, how)
    r = run_validate(folder, contract)
    served = None
    if sample != "rlds" and len(chosen) == 1 and not edited:  # templates edited: the file may not be named
        served = lerobot_episode_files(pristine, sample).get(chosen[0])
    assert_hostile_outcome(r, folder, chosen[0], hows[0], served)


@pytest.mark.parametrize("harness", ["lerobot", "tfrecord"])
def test_the_planting_seeds_replay_through_their_harness(harness, fuzz_corpus):
    """corpus.py's planting programs (links out, FIFOs, folders, device links, links inside, at
    data, video and metadata entries) pass through the atheris harness without a crash, and the
    harness restores its folder after each."""
    module = importlib.import_module(f"fuzz_{harness}")
    common = importlib.import_module("common")
    seeds = sorted((fuzz_corpus / harness).glob("plant-*.bin"))
    assert len(seeds) == 3 * len(common.PLANTS)
    for seed in seeds:
        common.guarded(module.one_input)(seed.read_bytes())
    folder = module._state["folder"]
    assert common.pristine_of(folder) == module._state["tree"]
    assert not [p for p in folder.rglob("*") if p.is_symlink() or not (p.is_file() or p.is_dir())]
