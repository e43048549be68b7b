"""filter: injected low-quality episodes rank lowest and go; intended failures stay labelled;
an operator with a 60% success rate is flagged; coverage names the under-filled cells."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from democli.errors import UsageError
from democli.formats.writer import write_episode
from democli.pipeline import RunOptions
from democli.pipeline.filter import filter_episodes
from democli.pipeline.validate import validate
from democli.stages.metrics import parse_weights, resolve_success
from democli.synth import make_episode, synthesize

RUN = RunOptions(workers=0, cache_dir=None)
SEED = 13
N = 48


def _write(folder: Path, index: int, ep) -> None:
    write_episode(
        folder / f"episode_{index:06d}.h5",
        timestamps=ep.timestamps,
        observations=ep.observations,
        actions=ep.actions,
        metadata=ep.metadata,
        observation_timestamps=ep.observation_timestamps,
        raw=ep.raw,
    )


def jerky(ep):
    """A shaky hand: a 2.5 Hz, 4 mm tremor on the end effector throughout."""
    t = ep.timestamps - ep.timestamps[0]
    shake = 0.004 * np.sin(2 * math.pi * 2.5 * t)
    ep.observations["ee_pose"][:, 0] += shake.astype(np.float32)
    ep.observations["ee_pose"][:, 1] += np.cos(2 * math.pi * 2.5 * t).astype(np.float32) * 0.004
    return ep


def slow(ep):
    """The same motion at half the speed: twice the frames, every signal stretched in time."""
    n = len(ep.timestamps)
    pos = np.arange(2 * n - 1) / 2.0
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, n - 1)
    frac = (pos - lo)[:, None]
    ep.timestamps = ep.timestamps[0] + np.arange(2 * n - 1) / ep.hz
    for group in (ep.observations, ep.actions):
        for k, a in list(group.items()):
            if a.dtype == np.uint8 or k == "gripper":
                group[k] = a[lo]
            else:
                group[k] = (a[lo] * (1 - frac) + a[hi] * frac).astype(a.dtype)
    ep.actions["delta_ee"] = (ep.actions["delta_ee"] / 2).astype(np.float32)
    ep.observation_timestamps = {k: ep.timestamps + 0.005 for k in ep.observation_timestamps}
    ep.raw = {}
    return ep


def detour(ep):
    """An inefficient path: a 12 cm sideways detour in the middle of the episode."""
    t = ep.timestamps - ep.timestamps[0]
    mid = t[-1] / 2
    ep.observations["ee_pose"][:, 1] += (0.12 * np.exp(-(((t - mid) / 0.9) ** 2))).astype(np.float32)
    return ep


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("filter")
    raw = root / "raw"
    synthesize(raw, episodes=N, seed=SEED, faults="none")
    variants = {i: make_episode(SEED, i)[0].metadata["task_variant"] for i in range(N)}
    injected: dict[str, str] = {}
    by_variant: dict[str, list[int]] = {}
    for i, v in sorted(variants.items()):
        if make_episode(SEED, i)[0].metadata["success"]:
            by_variant.setdefault(v, []).append(i)
    order = sorted(by_variant)
    plan = [("jerky", order[0]), ("slow", order[1]), ("pause", order[2]), ("detour", order[0])]
    for kind, variant in plan:
        i = by_variant[variant].pop(0)
        ep = make_episode(SEED, i, "idle_pause")[0] if kind == "pause" else make_episode(SEED, i)[0]
        ep = {"jerky": jerky, "slow": slow, "detour": detour}.get(kind, lambda e: e)(ep)
        _write(raw, i, ep)
        injected[f"episode_{i:06d}"] = kind
    # op9: 10 episodes, 6 successes (60%); two failures tagged as intended, two not
    extra = {}
    for j in range(10):
        i = N + j
        ep = make_episode(SEED, i)[0]
        md = dict(
            ep.metadata,
            operator_id="op9",
            session_id="op9-s01",
            success=j < 6,
            failure_mode=None if j < 6 else ("grasp_slip" if j < 8 else None),
        )
        ep.metadata = md
        _write(raw, i, ep)
        extra[f"episode_{i:06d}"] = md
    validate(raw, out=root / "v1", run=RUN)
    return root, injected, extra


def test_injected_rank_lowest_and_are_dropped(dataset, tmp_path):
    root, injected, _extra = dataset
    result = filter_episodes(root / "v1", out=tmp_path / "v2", drop_bottom=0.2, run=RUN)
    quality = json.loads((tmp_path / "v2" / "quality.json").read_text())
    removed = json.loads((tmp_path / "v2" / "removed.json").read_text())
    assert removed["stage"] == "filter"
    by_id = {r["episode"]: r for r in removed["removed"]}
    for eid, kind in injected.items():
        assert by_id[eid]["reason"] == "score", (eid, kind)
        assert by_id[eid]["metrics"]["rank_in_variant"] == 0 or kind in ("jerky", "detour"), (eid, kind)
        assert set(by_id[eid]["metrics"]) >= {"mean_jerk", "path_efficiency", "duration_s", "pause_s", "score"}
    # within each variant, the injected episodes hold the lowest ranks
    ranks: dict[str, list[tuple[int, str]]] = {}
    for eid, r in list(by_id.items()):
        if r["reason"] == "score":
            ranks.setdefault(r["metrics"]["variant"], []).append((r["metrics"]["rank_in_variant"], eid))
    for variant, rs in ranks.items():
        mine = sorted(e for e, k in injected.items() if by_id[e]["metrics"]["variant"] == variant)
        lowest = [eid for _, eid in sorted(rs)[: len(mine)]]
        assert sorted(lowest) == mine, (variant, sorted(rs), mine)
    for eid in by_id:
        assert eid not in quality["episodes"]
    kept_ids = {e["id"] for e in json.loads((tmp_path / "v2" / "dataset.json").read_text())["episodes"]}
    assert kept_ids.isdisjoint(by_id) and len(kept_ids) + len(by_id) == N + 10
    assert all(0.0 <= q["score"] <= 1.0 for q in quality["episodes"].values() if q["score"] is not None)
    assert result.report["filter"]["removed"]["failure"] >= 2


def test_failures_dropped_or_kept_labelled(dataset):
    root, _injected, extra = dataset
    result = filter_episodes(root / "v1", drop_bottom=0.0, run=RUN)
    removed = {r["episode"]: r for r in result.removed}
    for eid, md in extra.items():
        if md["success"]:
            continue
        if md["failure_mode"]:
            q = result.quality["episodes"][eid]
            assert q["label"] == "intended_failure" and q["score"] is None
        else:
            assert removed[eid]["reason"] == "failure"
    kept_all = filter_episodes(root / "v1", drop_bottom=0.0, keep_failures=True, run=RUN)
    assert not kept_all.removed


def test_operator_with_sixty_percent_success_is_flagged(dataset):
    root, _injected, _extra = dataset
    result = filter_episodes(root / "v1", run=RUN)
    op9 = result.quality["operators"]["op9"]
    assert op9["episodes"] == 10 and op9["success_rate"] == pytest.approx(0.6)
    flagged = [f for f in result.report["findings"] if f["code"] == "Q201"]
    assert any(f["message"].startswith("operator op9: success rate 60% under 80%") for f in flagged)
    assert not any("operator op1:" in f["message"] and "success" in f["message"] for f in flagged)


def test_coverage_lists_under_filled_cells(dataset):
    root, _injected, _extra = dataset
    result = filter_episodes(root / "v1", run=RUN)
    cov = result.quality["coverage"]
    assert cov["axes"] == ["task_variant", "object_id", "environment_config"]
    assert sum(c["episodes"] for c in cov["cells"]) == len(result.quality["episodes"])
    assert all(c["episodes"] < 3 and c["needed"] == 3 - c["episodes"] for c in cov["under_filled"])
    q202 = [f for f in result.report["findings"] if f["code"] == "Q202"]
    assert len(q202) == len(cov["under_filled"]) > 0


def test_same_bytes_with_one_and_two_workers(dataset, tmp_path):
    root, _i, _e = dataset
    filter_episodes(root / "v1", out=tmp_path / "a", run=RUN)
    filter_episodes(root / "v1", out=tmp_path / "b", run=RunOptions(workers=2, cache_dir=None))
    for name in ("quality.json", "removed.json", "dataset.json"):
        a = (tmp_path / "a" / name).read_bytes()
        b = (tmp_path / "b" / name).read_bytes()
        assert a == b or name == "dataset.json" and json.loads(a)["episodes"] == json.loads(b)["episodes"]


def test_success_precedence_and_weights():
    md = {"success": True}
    assert resolve_success(md, {"success": False}) == (False, "annotation")
    assert resolve_success(md, {"success": {"value": False, "status": "proposed"}}) == (True, "metadata")
    assert resolve_success({}, {"success": {"value": False, "status": "proposed"}}) == (False, "proposal")
    assert resolve_success({}, None) == (None, None)
    assert parse_weights("duration=0")["duration"] == 0.0
    with pytest.raises(UsageError) as exc:
        parse_weights("speed=1")
    assert exc.value.message == (
        "--weights: 'speed=1' should be NAME=NUMBER with NAME one of success, smoothness, efficiency, duration, pauses"
    )


def _bare_records(n: int) -> list[dict]:
    """Episodes as a dataset without operator_id, success or end-effector positions gives them:
    duration is the only metric there is."""
    from democli.stages.filter import prepare

    return prepare(
        [
            {
                "id": f"episode_{i:06d}",
                "metadata": {"task_variant": "pick"},
                "annotation": None,
                "metrics": {
                    "duration_s": 5.0 + i,
                    "mean_jerk": None,
                    "path_efficiency": None,
                    "pause_s": None,
                    "frames": 50 + 10 * i,
                },
            }
            for i in range(n)
        ]
    )


def test_a_score_on_one_signal_says_so_and_drops_nothing_by_default():
    from democli.stages.filter import decide, operator_report, score_basis, unknown_operators

    records = _bare_records(20)
    w = parse_weights(None)
    decided = decide(records, w, None, False)
    assert [i for i, d in decided.items() if d["dropped"]] == []
    basis = score_basis(records, w, None)
    assert basis["pick"]["signals"] == ["duration"] and basis["pick"]["drop_bottom"] == 0.0
    assert "1 signal (duration)" in basis["pick"]["reason"]
    # asked for explicitly, the longest two go
    asked = decide(records, w, 0.10, False)
    assert sorted(i for i, d in asked.items() if d["dropped"]) == ["episode_000018", "episode_000019"]
    # unknown success is not a failure, and a missing operator is no operator called "null"
    assert all(r["success"] is None for r in records)
    assert all(d["label"] == "ranked" for d in decided.values())
    assert operator_report(records, 0.8, 0.2) == {} and unknown_operators(records) == 20


def test_missing_operator_is_unknown_end_to_end(tmp_path):
    """Ten episodes without operator_id, four of them failed: no Q201 on an operator "null"."""
    raw = tmp_path / "raw"
    raw.mkdir()
    for i in range(10):
        ep = make_episode(5, i)[0]
        md = {k: v for k, v in ep.metadata.items() if k != "operator_id"}
        md.update(success=i < 6, failure_mode=None if i < 6 else "grasp_slip")
        ep.metadata = md
        _write(raw, i, ep)
    from conftest import CONTRACT

    (raw / "contract.yaml").write_text(
        CONTRACT.read_text().replace("min_per_cell: 3", "min_per_cell: 0").replace("operator_id, ", "")
    )
    result = filter_episodes(raw, run=RUN)
    assert [f for f in result.report["findings"] if f["code"] == "Q201"] == []
    assert result.report["filter"]["operators"] == {} and result.report["filter"]["unknown_operators"] == 10
    assert "null" not in json.dumps(result.quality["operators"])
    # the score rests on five signals here: the default share is dropped
    assert result.report["filter"]["score_basis"]
    assert all(
        len(b["signals"]) == 5 and b["drop_bottom"] == 0.10 for b in result.report["filter"]["score_basis"].values()
    )


def test_unknown_success_is_never_a_failure():
    """success missing, null, or the string "False" (M104): unknown, ranked, not dropped as failed."""
    from democli.stages.filter import decide, prepare

    metrics = {"duration_s": 5.0, "mean_jerk": 1.0, "path_efficiency": 0.9, "pause_s": 0.0}
    rows = [{}, {"success": None}, {"success": "False"}, {"success": False}, {"success": True}]
    records = prepare(
        [
            {"id": f"e{i}", "metadata": {**md, "task_variant": "v"}, "annotation": None, "metrics": metrics}
            for i, md in enumerate(rows)
        ]
    )
    assert [r["success"] for r in records] == [None, None, None, False, True]
    decided = decide(records, parse_weights(None), 0.0, False)
    assert {i: d["dropped"] for i, d in decided.items()} == {
        "e0": None,
        "e1": None,
        "e2": None,
        "e3": "failure",
        "e4": None,
    }
    assert decided["e0"]["components"]["success"] == 0.5


def _folder_state(path: Path) -> list[tuple[str, int]]:
    return sorted((str(p.relative_to(path)), p.stat().st_size) for p in path.rglob("*"))


def test_drop_ids_with_an_unknown_id_exits_2_and_writes_nothing(dataset, tmp_path):
    from typer.testing import CliRunner

    from democli.cli.app import app

    root, _injected, _extra = dataset
    before = _folder_state(root / "v1")
    ids = tmp_path / "drop.txt"
    ids.write_text("episode_000003\nepisod_000004\n")  # a typo in the second one
    out = tmp_path / "v2"
    result = CliRunner().invoke(
        app, ["filter", str(root / "v1"), "-o", str(out), "--drop-ids", str(ids), "--workers", "0", "--no-cache"]
    )
    assert result.exit_code == 2, result.output
    assert "episod_000004 (nearest: episode_000004" in result.output and str(ids) in result.output
    assert "Traceback" not in result.output
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith("v2")]
    assert _folder_state(root / "v1") == before


def test_drop_ids_drops_exactly_the_listed_episodes(dataset, tmp_path):
    root, _injected, _extra = dataset
    everything = sorted(e["id"] for e in json.loads((root / "v1" / "dataset.json").read_text())["episodes"])
    listed = ["episode_000005", "episode_000050", "episode_000002"]
    ids = tmp_path / "drop.txt"
    ids.write_text("# bad takes\n" + "\n".join(listed) + "\n\nepisode_000005\n")
    result = filter_episodes(root / "v1", out=tmp_path / "v2", drop_ids=ids, run=RUN)
    manifest = json.loads((tmp_path / "v2" / "dataset.json").read_text())
    assert sorted(e["id"] for e in manifest["episodes"]) == sorted(set(everything) - set(listed))
    removed = json.loads((tmp_path / "v2" / "removed.json").read_text())["removed"]
    assert [r["episode"] for r in removed] == sorted(listed)
    assert {r["reason"] for r in removed} == {"list"}
    assert all(r["message"] == "listed in --drop-ids drop.txt" for r in removed)
    assert result.report["filter"]["removed"] == {"failure": 0, "score": 0, "list": 3}
    assert manifest["stage"]["options"]["drop_ids"] == sorted(listed)


def test_keep_ids_from_report_json_keeps_exactly_those(dataset, tmp_path):
    root, _injected, _extra = dataset
    report = {
        "findings": [
            {"code": "Q101", "episode": "episode_000007"},
            {"code": "T107", "episode": "episode_000011"},
            {"code": "Q101", "episode": "episode_000007"},
        ]
    }
    ids = tmp_path / "report.json"
    ids.write_text(json.dumps(report))
    filter_episodes(root / "v1", out=tmp_path / "v2", keep_ids=ids, run=RUN)
    manifest = json.loads((tmp_path / "v2" / "dataset.json").read_text())
    assert [e["id"] for e in manifest["episodes"]] == ["episode_000007", "episode_000011"]
    quality = json.loads((tmp_path / "v2" / "quality.json").read_text())
    assert sorted(quality["episodes"]) == ["episode_000007", "episode_000011"]


def test_id_lists_refuse_bad_combinations(dataset, tmp_path):
    root, _injected, _extra = dataset
    ids = tmp_path / "ids.txt"
    ids.write_text("episode_000001\n")
    with pytest.raises(UsageError, match="together"):
        filter_episodes(root / "v1", keep_ids=ids, drop_ids=ids, run=RUN)
    with pytest.raises(UsageError, match="--drop-bottom"):
        filter_episodes(root / "v1", drop_ids=ids, drop_bottom=0.2, run=RUN)
    (tmp_path / "empty.json").write_text("{}")
    with pytest.raises(UsageError, match="no episode ids"):
        filter_episodes(root / "v1", drop_ids=tmp_path / "empty.json", run=RUN)


def test_a_real_sample_without_task_variants_is_named_as_such(tmp_path):
    """dobot_cr5_v21 (LeRobot v2.1) has no task_variant and one score signal: the note names the
    group of episodes it is about, not a variant called "(unknown)"."""
    from typer.testing import CliRunner

    from conftest import shared_data
    from democli.cli.app import app

    sample = shared_data("lerobot/dobot_cr5_v21")
    runner = CliRunner()
    inferred = runner.invoke(app, ["contract", "infer", str(sample)])
    assert inferred.exit_code == 0, inferred.output
    contract = tmp_path / "contract.yaml"
    contract.write_text(inferred.stdout)
    result = runner.invoke(app, ["filter", str(sample), "--contract", str(contract), "--workers", "0", "--no-cache"])
    assert result.exit_code == 0, result.output
    assert "filter: episodes without a task_variant: the score rests on 1 signal (duration)" in result.output
    assert "(unknown)" not in result.output
