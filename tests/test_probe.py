"""probe: a small BC policy catches what per-episode rules cannot (a shifted action stream, shuffled
actions, wrong statistics), stays quiet on clean data, and gives the same numbers on every run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

import probe_data
from democli.cli.app import app
from democli.errors import UsageError
from democli.pipeline import RunOptions
from democli.pipeline.probe import probe
from democli.pipeline.validate import validate
from democli.stages import probe as stage

from conftest import snapshot


@pytest.fixture(scope="module")
def clean():
    version = probe_data.base()
    return version, probe(version, run=probe_data.RUN)


def test_clean_data_plateaus_with_no_finding(clean):
    version, result = clean
    p = result.probe
    assert result.report["findings"] == [] and result.report["schema"] == 1
    assert p["verdict"] == "plateau"
    assert len(p["train_loss"]) == len(p["val_loss"]) == 50
    assert min(p["val_loss"]) < 0.5 * p["baseline_val_loss"]
    assert p["alignment"]["best_shift"] == 0
    losses = {int(k): v for k, v in p["alignment"]["val_loss_by_shift"].items()}
    assert min(losses, key=losses.get) == 0
    # the continuous action dimensions are learnt; the gripper command is barely visible in the state
    assert all(p["r2"][f"delta_ee.{d}"] > 0.8 for d in range(6))
    assert p["normalisation"]["mismatch"] == {} and p["groups"] == []
    assert p["episodes"]["train"] > 0 and p["episodes"]["val"] > 0 and not p["episodes"]["sampled"]


def test_identical_numbers_on_a_rerun_and_any_worker_count(clean):
    version, first = clean
    again = probe(version, run=RunOptions(workers=2, cache_dir=None))
    assert json.dumps(again.report, sort_keys=True) == json.dumps(first.report, sort_keys=True)


@pytest.mark.parametrize("lag,way", [(3, "lag"), (-2, "lead")])
def test_shifted_actions_are_named_with_their_lag_and_sign(tmp_path, lag, way):
    version = probe_data.lagged(tmp_path / "v", lag)
    # every per-episode and dataset rule passes the shifted stream
    assert [f["code"] for f in validate(version, run=probe_data.RUN).report["findings"]] == []
    result = probe(version, epochs=10, run=probe_data.RUN)
    assert result.probe["alignment"]["best_shift"] == lag
    assert [f["code"] for f in result.report["findings"]] == ["T112"]
    assert f"actions {way} observations by {abs(lag)} frames" in result.report["findings"][0]["message"]


def test_an_end_effector_frame_offset_in_one_session_is_named(tmp_path):
    version, session = probe_data.pose_offset(tmp_path / "v", 0.03)
    findings = probe(version, epochs=10, run=probe_data.RUN).report["findings"]
    assert {(f["code"], f["key"]) for f in findings} == {("P104", f"metadata/session_id={session}")}
    assert any("observations/ee_pose sits at ee_pose.0 +" in f["message"] for f in findings)


def test_an_absolute_target_lead_is_measured_not_judged(tmp_path):
    version = probe_data.lagged(tmp_path / "v", 3)
    text = (version / "contract.yaml").read_text().replace("action_type: delta", "action_type: absolute")
    (tmp_path / "c.yaml").write_text(text)
    p = probe(version, contract=tmp_path / "c.yaml", new_contract=True, epochs=5, run=probe_data.RUN)
    assert p.probe["alignment"]["best_shift"] == 3 and not p.probe["alignment"]["judged"]
    assert p.report["findings"] == []


def test_shuffled_actions_are_no_better_than_the_mean_action(tmp_path):
    version = probe_data.restat(probe_data.shuffled(tmp_path / "v"))
    p = probe(version, epochs=20, run=probe_data.RUN)
    assert p.probe["verdict"] == "no_better_than_baseline"
    assert min(p.probe["val_loss"]) >= stage.BASELINE_MARGIN * p.probe["baseline_val_loss"]
    assert [f["code"] for f in p.report["findings"]] == ["P101"]
    assert "no better than the mean action" in p.report["findings"][0]["message"]


def test_statistics_in_other_units_diverge_where_the_train_splits_do_not(tmp_path, clean):
    version = probe_data.stats_scaled(tmp_path / "v", "observations/ee_pose", 1e-5)
    p = probe(version, epochs=10, run=probe_data.RUN).probe
    assert p["verdict"] == "diverged" and clean[1].probe["verdict"] != "diverged"
    assert p["normalisation"]["mismatch"]["observations/ee_pose"][0]["dim"] == 0


def test_stats_over_every_episode_is_a_finding(tmp_path):
    version = probe_data.copy(tmp_path / "v")
    stats = json.loads((version / "stats.json").read_text())
    stats["episodes"] = "all"
    (version / "stats.json").write_text(json.dumps(stats))
    findings = probe(version, epochs=10, run=probe_data.RUN).report["findings"]
    assert [(f["code"], f["key"]) for f in findings] == [("P103", None)]


def test_contract_rules_change_a_probe_severity(tmp_path):
    version = probe_data.lagged(tmp_path / "v", 3)
    text = (version / "contract.yaml").read_text().replace("rules: {}", "rules: {T112: warning}")
    (tmp_path / "c.yaml").write_text(text)
    findings = probe(version, contract=tmp_path / "c.yaml", new_contract=True, epochs=5, run=probe_data.RUN).report[
        "findings"
    ]
    assert [(f["code"], f["severity"]) for f in findings] == [("T112", "warning")]


def test_without_stats_json_the_train_moments_normalise(clean):
    split_only = probe_data.base().parent / "v2"
    p = probe(split_only, epochs=3, run=probe_data.RUN)
    assert p.probe["normalisation"]["stats"].startswith("absent") and p.report["findings"] == []


def test_a_cap_on_frames_reads_evenly_spaced_episodes(clean):
    version, _ = clean
    p = probe(version, max_frames=2000, epochs=3, run=probe_data.RUN).probe
    assert p["episodes"]["sampled"] and p["rows"]["train"] + p["rows"]["val"] <= 2000
    assert len(p["val_loss"]) == 3


def test_the_network_learns_a_known_function():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 3)).astype(np.float32)
    y = np.stack([np.sin(x[:, 0]) + x[:, 1] * x[:, 2], x[:, 0] - x[:, 2]], 1).astype(np.float32)
    w, train_curve, val_curve = stage.train(x[:1600], y[:1600], x[1600:], y[1600:], stage.Config(epochs=30), 0)
    assert val_curve[-1] < 0.05 * float(y.var(0).mean()) and train_curve[-1] < train_curve[0]
    r2 = stage.r2(stage.predict(w, x[1600:]), y[1600:], y[:1600].mean(0))
    assert min(r2) > 0.9


def test_torch_backend_matches_numpy_within_one_percent():
    pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3000, 6)).astype(np.float32)
    y = np.stack([np.sin(x[:, 0]) + x[:, 1] * x[:, 2], x[:, 0] - x[:, 2]], 1).astype(np.float32)
    curves = {
        b: stage.train(x[:2500], y[:2500], x[2500:], y[2500:], stage.Config(epochs=20, backend=b), 0)[1:]
        for b in ("numpy", "torch")
    }
    for numpy_curve, torch_curve in zip(curves["numpy"], curves["torch"]):
        np.testing.assert_allclose(torch_curve, numpy_curve, rtol=0.01)


def test_verdicts_and_best_shift_on_known_curves():
    assert stage.verdict([1.0, 0.5, float("nan")], [1.0, 0.6, float("nan")], 1.0) == "diverged"
    assert stage.verdict([1.0, 2.0], [1.0, 2.0], 1.0) == "diverged"
    assert stage.verdict([1.0] + [0.9] * 20, [0.95] * 21, 1.0) == "no_better_than_baseline"
    assert stage.verdict([1.0] + [0.2] * 20, [0.3] * 21, 1.0) == "plateau"
    assert stage.verdict([1.0] + [0.2] * 20, [0.3] * 10 + [0.3 - 0.01 * i for i in range(11)], 1.0) == "improving"
    assert stage.best_shift({-1: 0.5, 0: 0.4, 1: 0.2}, 1.0) == 1
    assert stage.best_shift({-1: 0.5, 0: 0.4, 1: 0.39}, 1.0) == 0  # within LAG_GAIN of shift 0
    assert stage.best_shift({-1: 0.5, 0: 0.4, 1: 0.2}, 1.0, tolerance=1) == 0
    assert stage.best_shift({0: 1.0, 3: 0.95}, 1.0) == 0  # nothing explains the action


def test_cli_exit_codes_and_output_version(tmp_path):
    version = probe_data.lagged(tmp_path / "v", 3)
    before = snapshot(version)
    runner = CliRunner()
    r = runner.invoke(app, ["probe", str(version), "--workers", "0", "--epochs", "5", "--report-format", "json"])
    assert r.exit_code == 1, r.output
    assert [f["code"] for f in json.loads(r.stdout)["findings"]] == ["T112"]
    r = runner.invoke(app, ["probe", str(version), "--workers", "0", "--epochs", "5", "--fail-on", "none"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["probe", str(version), "-o", str(tmp_path / "out"), "--workers", "0", "--epochs", "5"])
    assert r.exit_code == 0, r.output
    written = json.loads((tmp_path / "out" / "reports" / "probe.json").read_text())
    assert written["schema"] == 1 and written["stage"] == "probe" and written["findings"][0]["code"] == "T112"
    manifest = json.loads((tmp_path / "out" / "dataset.json").read_text())
    assert manifest["stage"]["command"] == "probe" and (tmp_path / "out" / "stats.json").is_file()
    assert snapshot(version) == before


def test_usage_errors_name_what_to_do(tmp_path):
    runner = CliRunner()
    raw = probe_data.base().parent / "v1"  # validated, not split
    r = runner.invoke(app, ["probe", str(raw), "--workers", "0"])
    assert r.exit_code == 2 and "has no splits.json" in r.output and "democli split" in r.output
    r = runner.invoke(app, ["probe", str(probe_data.base()), "--epochs", "0"])
    assert r.exit_code == 2 and "--epochs must be at least 1" in r.output
    with pytest.raises(UsageError, match="--backend"):
        probe(probe_data.base(), backend="jax", run=probe_data.RUN)
    broken = probe_data.copy(tmp_path / "b")
    (broken / "stats.json").write_text("{")
    r = runner.invoke(app, ["probe", str(broken), "--workers", "0"])
    assert r.exit_code == 2 and "stats.json is not JSON" in r.output


def test_scaler_follows_each_policy():
    stats = {
        "a": {"policy": "mean_std", "mean": [1.0], "std": [2.0]},
        "b": {"policy": "min_max", "min": [0.0, 0.0], "max": [2.0, 4.0]},
    }
    s = stage.scaler_of([("a", 1), ("b", 2), ("c", 1)], stats)
    np.testing.assert_allclose(s(np.array([[3.0, 2.0, 0.0, 5.0]], np.float32)), [[1.0, 1.0, -1.0, 5.0]])
    assert math.isnan(stage.ridge_loss(np.zeros((0, 1)), np.zeros((0, 1)), np.zeros((1, 1)), np.zeros((1, 1))))


def test_the_report_of_a_probed_version_has_a_probe_section(tmp_path):
    """`democli report` on the version probe -o wrote shows the verdict, the losses, the best shift and
    the probe's findings; a version never probed has no such section."""
    from democli.pipeline.report import report
    from democli.visual.html import render_html

    version = probe_data.lagged(tmp_path / "v", 3)
    probe(version, out=tmp_path / "probed", epochs=10, run=probe_data.RUN)
    doc = report(tmp_path / "probed", run=probe_data.RUN).document
    p = doc["probe"]
    assert p["best_shift"] == 3 and p["epochs"] == 10 and [f["code"] for f in p["findings"]] == ["T112"]
    html = render_html(doc)
    assert '<section id="probe">' in html and "best action shift 3 frames" in html and "T112 actions lag" in html
    assert report(version, run=probe_data.RUN).document["probe"] is None
