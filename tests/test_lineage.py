"""democli log and diff: the lineage read from manifests alone."""

from __future__ import annotations

from typer.testing import CliRunner

from democli.cli.app import app
from democli.lineage import diff, lineage
from democli.pipeline import RunOptions
from democli.pipeline.clean import clean
from democli.pipeline.validate import validate

from conftest import ground_truth


def test_log_and_diff_after_clean(tmp_path, faulty_sample):
    run = RunOptions(workers=2, cache_dir=None)
    v1, v2 = tmp_path / "01-validate", tmp_path / "02-clean"
    validate(faulty_sample, out=v1, run=run)
    clean(v1, out=v2, run=run)
    steps = lineage(v2)
    assert [s.manifest["stage"]["command"] for s in steps] == ["clean", "validate"]
    assert steps[0].parent_ok is True and steps[1].parent_ok is None

    d = diff(v1, v2)
    errors = {
        f["episode"]
        for f in ground_truth(faulty_sample)
        if f["code"][0] in "FSM" and f["code"] not in ("S104",) or f["code"] in ("V101", "V102", "V105", "T101", "T103")
    }
    assert {r["episode"] for r in d["removed"]} == errors
    assert all(r["stage"] == "clean" and r["reason"] == "finding" and r["codes"] for r in d["removed"])
    assert d["added"] == [] and d["changed"] == []
    assert d["unchanged"] == 60 - len(errors)

    r = CliRunner().invoke(app, ["log", str(v2)])
    assert r.exit_code == 0
    first, second = r.output.splitlines()[:2]
    assert first.startswith(f"{v2}: clean (") and f"-> {60 - len(errors)} episodes, removed {len(errors)}" in first
    assert second.startswith(f"  {v1}: validate (")
    r = CliRunner().invoke(app, ["diff", str(v1), str(v2)])
    assert r.exit_code == 0
    assert r.output.splitlines()[-1] == f"0 added, {len(errors)} removed, 0 changed, {60 - len(errors)} unchanged"
    assert "removed  " in r.output and "by clean (finding: " in r.output


def test_log_notices_a_changed_parent(tmp_path, clean_sample):
    run = RunOptions(workers=2, cache_dir=None)
    v1, v2 = tmp_path / "v1", tmp_path / "v2"
    validate(clean_sample, out=v1, run=run)
    clean(v1, out=v2, run=run)
    manifest = v1 / "dataset.json"
    manifest.write_text(manifest.read_text().replace('"name"', '"name" ', 1))
    assert lineage(v2)[0].parent_ok is False
    r = CliRunner().invoke(app, ["log", str(v2)])
    assert "parent ../v1 is missing or changed since" in r.output
    assert r.exit_code == 1
