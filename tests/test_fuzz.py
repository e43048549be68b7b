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
