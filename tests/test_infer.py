"""contract infer: a draft contract under which validate finds no schema (S) faults."""

from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import ROOT, shared_data
from democli.contract import load_contract
from democli.infer import infer_contract, round_out
from democli.pipeline import RunOptions
from democli.pipeline.validate import validate

RUN = RunOptions(workers=2, cache_dir=None)


@pytest.mark.parametrize("sample", ["lerobot/reachy2_apple_storage_v30", "lerobot/unitree_g1_inspire_v21",
                                    "rlds/bridge_debug"])
def test_infer_on_real_samples_gives_no_schema_findings(tmp_path, sample):
    path = shared_data(sample)
    out = tmp_path / "my.yaml"
    proc = subprocess.run([sys.executable, "-m", "democli", "contract", "infer", str(path)],
                          capture_output=True, text=True, env={"PYTHONPATH": str(ROOT / "src"), "PATH": ""})
    assert proc.returncode == 0, proc.stderr
    out.write_text(proc.stdout)
    assert "CONFIRM" in proc.stdout
    contract = load_contract(out)
    assert contract.keys
    report = validate(path, contract=out, run=RUN).report
    assert not [f for f in report["findings"] if f["code"].startswith("S")]
    assert not [f for f in report["findings"] if f["code"] in ("V102", "V103", "M102", "T104")]


def test_infer_on_synthetic_canonical(clean_sample, tmp_path):
    result = infer_contract(clean_sample, sample=10)
    out = tmp_path / "c.yaml"
    out.write_text(result.text)
    c = load_contract(out)
    assert c.control_hz == 10
    assert c.observations["joint_positions"].shape == (7,) and c.observations["joint_positions"].dtype == "float32"
    assert c.observations["image_wrist"].is_image
    assert c.actions["gripper"].kind == "binary"
    assert {"task_id", "operator_id", "session_id"} <= set(c.metadata_required)
    report = validate(clean_sample, contract=out, run=RUN).report
    assert not [f for f in report["findings"] if f["code"].startswith("S")]


def test_round_out_never_lands_on_a_value():
    for lo, hi in [(0.0, 1.0), (-3.2, 3.2), (0.1234, 0.5678), (-0.001, 0.0)]:
        a, b = round_out(lo, hi)
        assert a < lo and b > hi
