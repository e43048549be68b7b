"""split: leak-free groups, largest-remainder allocation, holdout, sticky growth, exact refusals."""

from __future__ import annotations

import json
import shutil
from collections import Counter, defaultdict
from pathlib import Path

import h5py
import pytest
from typer.testing import CliRunner

from democli.cli.app import app
from democli.errors import UsageError
from democli.pipeline import RunOptions
from democli.pipeline.split import split
from democli.pipeline.validate import validate
from democli.synth import synthesize

from conftest import CONTRACT

RUN = RunOptions(workers=0, cache_dir=None)


def metadata(version: Path) -> dict[str, dict]:
    out = {}
    for e in json.loads((version / "dataset.json").read_text())["episodes"]:
        with h5py.File(version / e["source"]["path"], "r") as f:
            out[e["id"]] = json.loads(f.attrs["metadata"])
    return out


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("split") / "raw"
    synthesize(out, episodes=60, seed=21, faults="none")
    return out


@pytest.fixture(scope="module")
def v1(raw, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("split") / "v1"
    validate(raw, out=out, run=RUN)
    return out


def test_groups_never_straddle_and_ratios_hold(v1, tmp_path):
    result = split(v1, out=tmp_path / "v2", run=RUN)
    doc = json.loads((tmp_path / "v2" / "splits.json").read_text())
    assert doc == result.splits and sorted(doc) == ["counts", "democli", "episodes", "policy", "schema", "seed"]
    meta = metadata(v1)
    by_session = defaultdict(set)
    for eid, s in doc["episodes"].items():
        by_session[meta[eid]["session_id"]].add(s)
    assert all(len(s) == 1 for s in by_session.values()), by_session
    biggest = max(Counter(m["session_id"] for m in meta.values()).values())
    n = len(meta)
    for k, ratio in {"train": 0.8, "val": 0.1, "test": 0.1}.items():
        assert doc["counts"][k] > 0
        assert abs(doc["counts"][k] - ratio * n) <= biggest, (k, doc["counts"], biggest)
    strata = result.report["split"]["strata"]
    assert sum(row["episodes"] for row in strata.values()) == n
    largest = result.report["split"]["action_distance"]["largest"]
    assert largest["key"].startswith("actions/") and largest["distance"] >= 0
    assert json.loads((tmp_path / "v2" / "reports" / "split.json").read_text())["stage"] == "split"


def test_same_bytes_across_runs_workers_and_listing_order(v1, tmp_path):
    split(v1, out=tmp_path / "a", run=RUN)
    split(v1, out=tmp_path / "b", run=RunOptions(workers=2, cache_dir=None))
    shuffled = tmp_path / "shuffled"
    shutil.copytree(v1, shuffled)
    manifest = json.loads((shuffled / "dataset.json").read_text())
    manifest["episodes"] = manifest["episodes"][::2] + manifest["episodes"][1::2][::-1]
    (shuffled / "dataset.json").write_text(json.dumps(manifest))
    split(shuffled, out=tmp_path / "c", run=RUN)
    a = (tmp_path / "a" / "splits.json").read_bytes()
    assert a == (tmp_path / "b" / "splits.json").read_bytes() == (tmp_path / "c" / "splits.json").read_bytes()
    other = split(v1, seed=5, run=RUN).splits
    assert other["episodes"] != json.loads(a)["episodes"] and other["seed"] == 5


def test_holdout_goes_to_test(v1, tmp_path):
    contract = tmp_path / "holdout.yaml"
    contract.write_text(CONTRACT.read_text().replace("holdout: {}", "holdout: {object_id: [mug_1]}"))
    doc = split(v1, contract=contract, new_contract=True, run=RUN).splits
    meta = metadata(v1)
    held = [eid for eid, m in meta.items() if m["object_id"] == "mug_1"]
    assert held and all(doc["episodes"][eid] == "test" for eid in held)
    sessions = {meta[eid]["session_id"] for eid in held}
    assert all(doc["episodes"][eid] == "test" for eid, m in meta.items() if m["session_id"] in sessions)
    assert doc["policy"]["holdout"] == {"object_id": ["mug_1"]}


def test_appending_a_batch_keeps_every_old_assignment(raw, tmp_path):
    first, grown = tmp_path / "first", tmp_path / "grown"
    first.mkdir()
    shutil.copy(raw / "contract.yaml", first)
    for p in sorted(raw.glob("*.h5"))[:35]:
        shutil.copy(p, first)
    shutil.copytree(raw, grown)
    validate(first, out=tmp_path / "f1", run=RUN)
    old = split(tmp_path / "f1", out=tmp_path / "f2", run=RUN).splits["episodes"]
    validate(grown, out=tmp_path / "g1", run=RUN)
    result = split(tmp_path / "g1", previous=tmp_path / "f2", out=tmp_path / "g2", run=RUN)
    new = result.splits["episodes"]
    assert len(new) == 60 and all(new[eid] == s for eid, s in old.items())
    assert result.report["split"]["kept_from_previous"] == 35
    # the lineage counts too: splitting a version that already has splits changes nothing
    again = split(tmp_path / "f2", seed=99, run=RUN).splits["episodes"]
    assert again == old


def test_refusals_have_exact_messages(v1, tmp_path):
    with pytest.raises(UsageError) as exc:
        split(v1, ratios="train=0.1,val=0.45,test=0.45", group_by="task_id", run=RUN)
    assert exc.value.message == (
        "split 'train' would be empty: 1 group (task_id) cannot fill ratios train 0.1, val 0.45, test 0.45"
    )
    dup = tmp_path / "dup"
    shutil.copytree(v1, dup)
    manifest = json.loads((dup / "dataset.json").read_text())
    manifest["episodes"].append(manifest["episodes"][0])
    (dup / "dataset.json").write_text(json.dumps(manifest))
    with pytest.raises(UsageError) as exc:
        split(dup, run=RUN)
    assert exc.value.message == "episode id 'episode_000000' appears twice in the input"
    r = CliRunner().invoke(
        app, ["split", str(v1), "--ratios", "train=0.1,val=0.45,test=0.45", "--group-by", "task_id", "--workers", "0"]
    )
    assert r.exit_code == 2
    assert r.output.startswith("Error: split 'train' would be empty: 1 group (task_id) cannot fill ratios")
    assert not (tmp_path / "out").exists()


def _q210(report: dict) -> list[tuple]:
    return [(f["code"], f["severity"], f["key"]) for f in report["findings"]]


def test_four_episodes_go_through_with_an_empty_test_split(tmp_path):
    """4 episodes cannot fill 0.8 / 0.1 / 0.1: train 3, val 1, test empty with a Q210 warning,
    and the version is written (exit 0 through the CLI)."""
    synthesize(tmp_path / "raw", episodes=4, seed=2, faults="none")
    validate(tmp_path / "raw", out=tmp_path / "v1", run=RUN)
    result = split(tmp_path / "v1", out=tmp_path / "v2", run=RUN)
    assert result.splits["counts"] == {"train": 3, "val": 1, "test": 0}
    assert _q210(result.report) == [("Q210", "warning", "splits/test")]
    assert result.report["split"]["empty"] == ["test"]
    assert (
        "split 'test' is empty: 4 groups (session_id) cannot fill ratios train 0.8, val 0.1, test 0.1; left empty"
        == result.report["findings"][0]["message"]
    )
    assert json.loads((tmp_path / "v2" / "splits.json").read_text())["counts"]["test"] == 0
    r = CliRunner().invoke(app, ["split", str(tmp_path / "v1"), "-o", str(tmp_path / "v2b"), "--workers", "0"])
    assert r.exit_code == 0, r.output


def test_the_three_episode_real_sample_goes_through_split(tmp_path):
    from conftest import shared_data
    from democli.infer import infer_contract

    sample = shared_data("lerobot/reachy2_apple_storage_v30")
    contract = tmp_path / "c.yaml"
    contract.write_text(infer_contract(sample).text)
    validate(sample, out=tmp_path / "v1", contract=contract, run=RUN)
    result = split(tmp_path / "v1", out=tmp_path / "v2", run=RUN)
    assert result.splits["counts"] == {"train": 3, "val": 0, "test": 0}
    assert _q210(result.report) == [("Q210", "warning", "splits/val"), ("Q210", "warning", "splits/test")]


def test_unknown_success_is_its_own_stratum_not_null():
    from democli.stages.split import Policy, build_groups

    eps = [
        {"id": "a", "metadata": {"success": True}},
        {"id": "b", "metadata": {}},
        {"id": "c", "metadata": {"success": None}},
        {"id": "d", "metadata": {"success": False}},
    ]
    groups = build_groups(eps, Policy({"train": 1.0}, stratify_by=("success",)), {})
    assert [g.stratum for g in groups] == ["success=true", "success=(unknown)", "success=(unknown)", "success=false"]
