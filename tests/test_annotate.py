"""annotate: the contract block, sidecars, machine proposals against the generator's truth,
Label Studio round trips, agreement against a hand computation, and the pipeline flow."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from democli.annotations import auto, labelstudio, sidecar
from democli.annotations.agreement import cohen_kappa
from democli.cli.app import app
from democli.contract import SuccessCriterion, load_contract, parse_contract
from democli.errors import ContractError, InputError
from democli.pipeline import RunOptions
from democli.pipeline import annotate as pipe
from democli.pipeline.validate import validate
from democli.synth import make_episode, phase_truth, synthesize

HERE = Path(__file__).resolve().parent
FIXTURE = HERE / "annotate_data" / "label_studio_export.json"
REFERENCE = HERE.parent / "contracts" / "tabletop-pick-place.yaml"
PACKAGED = HERE.parent / "src" / "democli" / "contracts" / "tabletop-pick-place.yaml"
RUN = RunOptions(workers=0, cache_dir=None)
LABELS = ("reach", "grasp", "transport", "place")
BLOCK = """
annotation:
  min_agreement: 0.95
  boundary_tolerance_frames: 5
  subtasks: [reach, grasp, transport, place]
  success:
    gripper: gripper
    open_at_end: true
    load: {stream: wrist_force, axis: 2, min: 0.5}
"""
runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def with_block(tmp_path: Path, block: str = BLOCK) -> Path:
    path = tmp_path / "annotated.yaml"
    path.write_text(REFERENCE.read_text(encoding="utf-8") + block, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def versions(tmp_path_factory):
    """8 synthetic episodes (seed 5) validated into v1 with the annotation block, and v2 = annotate auto."""
    root = tmp_path_factory.mktemp("annotate")
    raw = root / "raw"
    synthesize(raw, episodes=8, seed=5, faults="none")
    (raw / "contract.yaml").write_text(PACKAGED.read_text(encoding="utf-8") + BLOCK, encoding="utf-8")
    validate(raw, out=root / "v1", run=RUN)
    pipe.auto(root / "v1", out=root / "v2", run=RUN)
    return root


# --------------------------------------------------------------------------- contract


def test_block_absent_keeps_the_hash_and_present_is_normalised(tmp_path):
    # The reference contracts' hash from before the annotation block existed.
    before = "9b142199236f8abbf7a4aa849893dd6ed3d4185b03ee783784deb602848205e2"
    for path in (REFERENCE, PACKAGED):
        c = load_contract(path)
        assert c.annotation is None and "annotation" not in c.to_dict() and c.sha256 == before
    c = load_contract(with_block(tmp_path))
    assert c.sha256 != before
    assert c.to_dict()["annotation"] == {
        "min_agreement": 0.95,
        "boundary_tolerance_frames": 5,
        "subtasks": list(LABELS),
        "success": {
            "gripper": "gripper",
            "open_at_end": True,
            "load": {"stream": "wrist_force", "axis": 2, "min": 0.5},
        },
    }
    again = parse_contract(c.dump_yaml())
    assert again.sha256 == c.sha256
    defaults = load_contract(with_block(tmp_path, "\nannotation: {}\n"))
    assert defaults.annotation.min_agreement == 0.95 and defaults.annotation.subtasks == LABELS


@pytest.mark.parametrize(
    "block, field, message",
    [
        ("annotation: {min_agreement: 1.5}", "annotation.min_agreement", "must be at most 1"),
        ("annotation: {boundary_tolerance_frames: -1}", "annotation.boundary_tolerance_frames", "must be at least 0"),
        ("annotation: {subtasks: [reach, reach]}", "annotation.subtasks", "sub-task labels must be distinct"),
        ("annotation: {tolerance: 5}", "annotation.tolerance", "unknown key 'tolerance'"),
        (
            "annotation: {success: {gripper: delta_ee}}",
            "annotation.success.gripper",
            "'delta_ee' must be a binary action (kind: binary)",
        ),
        ("annotation: {success: {gripper: claw}}", "annotation.success.gripper", "'claw' is not a declared action key"),
        (
            "annotation: {success: {region: {position: 'ee_pose[0:3]', min: [0, 0], max: [1, 1, 1]}}}",
            "annotation.success.region.min",
            "expected 3 numbers, one per coordinate of ee_pose[0:3]",
        ),
        (
            "annotation: {success: {load: {stream: wrist_force}}}",
            "annotation.success.load.min",
            "required field is missing",
        ),
    ],
)
def test_block_is_checked_strictly(tmp_path, block, field, message):
    path = with_block(tmp_path, "\n" + block + "\n")
    with pytest.raises(ContractError) as exc:
        load_contract(path)
    assert exc.value.field == field and message in str(exc.value)
    assert exc.value.line == len(REFERENCE.read_text().splitlines()) + 2


# --------------------------------------------------------------------------- sidecar


def test_sidecar_names_stay_inside_annotations():
    assert sidecar.relpath("episode_000001") == "annotations/episode_000001.json"
    for bad in ("../escape", "a/b", "", ".hidden", "x\x00y"):
        with pytest.raises(InputError):
            sidecar.relpath(bad)


def test_malformed_sidecar_is_an_input_error(versions, tmp_path):
    import shutil

    v = tmp_path / "v"
    shutil.copytree(versions / "v2", v)
    path = v / "annotations" / "episode_000000.json"
    path.unlink()  # a hard link into v2: replace it, never write through it
    path.write_text(json.dumps({"schema_version": 2}), encoding="utf-8")
    r = invoke("annotate", "agreement", v)
    assert r.exit_code == 2
    assert "schema_version 2 is not supported (expected 1)" in r.output


# --------------------------------------------------------------------------- auto against the truth


def test_phase_truth_is_written_beside_the_episodes(tmp_path):
    out = synthesize(tmp_path / "raw", episodes=3, seed=2).path
    doc = json.loads((out / "phases.json").read_text())
    assert doc["phases"] == list(LABELS)
    for i in range(3):
        assert doc["episodes"][f"episode_{i:06d}"] == phase_truth(make_episode(2, i)[0])


HELD = SuccessCriterion(load=("wrist_force", 2, 0.5))


def _auto(ep, criterion=HELD):
    pos = ep.observations["ee_pose"][:, :3].astype(np.float64)
    segs, evidence = auto.segment(ep.timestamps, pos, ep.actions["gripper"], LABELS)
    force, stamps = ep.raw["wrist_force"]
    verdict, _ = auto.success(
        criterion, ep.timestamps, ep.actions["gripper"], None, (stamps, force[:, 2].astype(np.float64)), segs
    )
    return segs, evidence, verdict


@pytest.mark.parametrize("kind", [None, "idle_pause", "frame_drop"])
def test_auto_boundaries_land_within_five_frames_of_the_generator(kind):
    worst = 0
    for i in range(25):
        ep, _ = make_episode(13, i, kind)
        segs, evidence, _ = _auto(ep)
        truth = phase_truth(ep)["segments"]
        assert [s["label"] for s in segs] == list(LABELS), evidence
        assert segs[0]["start"] == 0 and segs[-1]["end"] == ep.frames - 1
        assert all(a["end"] + 1 == b["start"] for a, b in zip(segs, segs[1:]))
        worst = max(worst, *(abs(a["start"] - b["start"]) for a, b in zip(segs, truth)))
    assert worst <= 5


def test_auto_success_from_the_wrist_load_matches_the_generator():
    verdicts, truths = [], []
    for i in range(80):
        ep, _ = make_episode(21, i)
        verdicts.append(_auto(ep)[2])
        truths.append(ep.metadata["success"])
    assert truths.count(False) >= 3  # the sample holds dropped and missed grasps
    assert verdicts == truths


def test_auto_success_needs_a_release_and_a_region():
    ep, _ = make_episode(21, 0)
    g = ep.actions["gripper"]
    never = np.ones_like(g)
    crit = SuccessCriterion()
    assert auto.success(crit, ep.timestamps, never, None, None, [])[0] is False  # never grasped
    assert auto.success(crit, ep.timestamps, g, None, None, [])[0] is True
    assert auto.success(crit, ep.timestamps, None, None, None, [])[0] is None  # cannot tell
    last = ep.observations["ee_pose"][-1, :3].astype(float)
    ref = load_contract(REFERENCE).positions[0]
    inside = SuccessCriterion(region=(ref, tuple(last - 0.01), tuple(last + 0.01)))
    outside = SuccessCriterion(region=(ref, tuple(last + 0.01), tuple(last + 0.02)))
    pos = ep.observations["ee_pose"][:, :3]
    assert auto.success(inside, ep.timestamps, g, pos, None, [])[0] is True
    assert auto.success(outside, ep.timestamps, g, pos, None, [])[0] is False


def test_auto_writes_machine_proposals_the_same_with_one_and_two_workers(versions, tmp_path):
    two = tmp_path / "two"
    pipe.auto(versions / "v1", out=two, run=RunOptions(workers=2, cache_dir=None))
    one = sorted((versions / "v2" / "annotations").iterdir())
    assert [p.name for p in one] == [f"episode_{i:06d}.json" for i in range(8)]
    for p in one:
        assert p.read_bytes() == (two / "annotations" / p.name).read_bytes()
        doc = sidecar.check(json.loads(p.read_text()), p.name)
        assert doc["success"]["set_by"] == "machine" and doc["segments_set_by"] == "machine"
        assert doc["proposal"]["by"] == "democli annotate auto"
        truth = phase_truth(make_episode(5, int(p.stem[-6:]))[0])["segments"]
        assert max(abs(a["start"] - b["start"]) for a, b in zip(doc["segments"], truth)) <= 5
    manifest = json.loads((versions / "v2" / "dataset.json").read_text())
    assert manifest["stage"]["command"] == "annotate auto"
    assert "annotations/episode_000000.json" in manifest["sidecars"]
    v1 = json.loads((versions / "v1" / "dataset.json").read_text())
    assert [e["hash"] for e in manifest["episodes"]] == [e["hash"] for e in v1["episodes"]]


# --------------------------------------------------------------------------- agreement by hand


def test_kappa_equals_the_hand_computation():
    # A = T T T T T F F T, B = T T T F T F T T: 6 of 8 agree, p_o = 0.75.
    # p_A(T) = 6/8, p_B(T) = 6/8: p_e = 0.75*0.75 + 0.25*0.25 = 0.625.
    # kappa = (0.75 - 0.625) / (1 - 0.625) = 0.125 / 0.375 = 1/3
    a = [True, True, True, True, True, False, False, True]
    b = [True, True, True, False, True, False, True, True]
    p_o, kappa = cohen_kappa(a, b)
    assert p_o == 0.75 and kappa == pytest.approx(1 / 3)
    assert cohen_kappa([True, True], [True, True]) == (1.0, None)  # p_e = 1: undefined


@pytest.fixture(scope="module")
def imported(versions):
    pipe.import_label_studio(versions / "v2", FIXTURE, out=versions / "v3", run=RUN)
    return versions / "v3"


def test_import_keeps_every_annotator_and_reads_label_studio_frames(imported):
    doc = sidecar.read(imported, "episode_000000")
    assert sorted(doc["annotators"]) == ["carol@example.com", "user_1", "user_2"]
    # Label Studio's frame 1 is democli's frame 0.
    assert doc["annotators"]["user_1"]["segments"] == [
        {"label": "reach", "start": 0, "end": 29},
        {"label": "grasp", "start": 30, "end": 49},
        {"label": "transport", "start": 50, "end": 69},
        {"label": "place", "start": 70, "end": 99},
    ]
    assert doc["annotators"]["user_1"]["source"] == {"tool": "label-studio", "task": 1, "annotation": 101}
    assert doc["proposal"]["by"] == "democli annotate auto"  # the machine's proposal stays beside them
    assert doc["success"] == {"value": True, "set_by": "annotator", "by": ["carol@example.com", "user_1", "user_2"]}
    # user_2 changed their mind on episode 5: the later annotation counts; all three say failure.
    five = sidecar.read(imported, "episode_000005")
    assert five["annotators"]["user_2"]["success"] is False
    assert five["success"]["set_by"] == "annotator" and five["success"]["value"] is False
    assert five["failure_mode"] == "grasp_slip" and five["notes"] == "user_1: object wobbles at the end"
    # A skipped (cancelled) task is not a label; a disputed one falls back to the machine.
    assert "user_4" not in sidecar.read(imported, "episode_000002")["annotators"]
    three = sidecar.read(imported, "episode_000003")
    assert three["success"]["set_by"] == "machine"


def test_agreement_numbers_equal_the_hand_computation(imported):
    result = pipe.agreement(imported)
    a = result.agreement
    pairs = {tuple(p["annotators"]): p for p in a["pairs"]}
    # user_1 (A) / user_2 (B): see test_kappa_equals_the_hand_computation: 0.75 and 1/3.
    ab = pairs[("user_1", "user_2")]
    assert (ab["episodes"], ab["raw_agreement"]) == (8, 0.75) and ab["kappa"] == pytest.approx(1 / 3)
    # carol (C) labelled episodes 0-6 as A did: p_o = 1, p_e = (5/7)^2 + (2/7)^2 = 29/49, kappa 1.
    ac = pairs[("carol@example.com", "user_1")]
    assert (ac["episodes"], ac["raw_agreement"]) == (7, 1.0) and ac["kappa"] == pytest.approx(1.0)
    # B / C on 0-6: B = T T T F T F T, C = T T T T T F F: p_o = 5/7, p_e = 29/49,
    # kappa = (35/49 - 29/49) / (20/49) = 6/20 = 0.3.
    bc = pairs[("carol@example.com", "user_2")]
    assert bc["raw_agreement"] == pytest.approx(5 / 7) and bc["kappa"] == pytest.approx(0.3)
    # Pooled: (6 + 7 + 5) / (8 + 7 + 7) = 18/22; Light's kappa (1/3 + 1 + 0.3) / 3 = 0.5444.
    assert a["success"]["comparisons"] == 22
    assert a["success"]["raw_agreement"] == pytest.approx(18 / 22)
    assert a["success"]["kappa"] == pytest.approx((1 / 3 + 1 + 0.3) / 3)
    # Boundaries (user_1 / user_2 on episodes 0 and 1): grasp 31 vs 33 (ok), transport 51 vs 58
    # (7 > 5), place 71 vs 71; episode 1 identical: 5 of 6 within ±5 frames.
    b = a["boundaries"]
    assert (b["comparisons"], b["agreement"]) == (6, pytest.approx(5 / 6))
    assert b["by_label"]["transport"] == {"agree": 1, "comparisons": 2, "agreement": 0.5}
    assert [d["episode"] for d in a["disagreements"]] == ["episode_000000", "episode_000003", "episode_000006"]
    assert a["disagreements"][0]["boundaries"] == [{"label": "transport", "user_1": 50, "user_2": 57}]
    assert result.passed is False and result.threshold == 0.95


def test_agreement_cli_exits_one_below_the_threshold(imported):
    r = invoke("annotate", "agreement", imported)
    assert r.exit_code == 1
    assert "success: raw agreement 81.8% over 22 pairwise comparisons, kappa 0.544 (threshold 95%)" in r.output
    assert "  episode_000003: success carol@example.com=True, user_1=True, user_2=False" in r.output
    r = invoke("annotate", "agreement", imported, "--min-agreement", "0.8", "--report-format", "json")
    assert r.exit_code == 0
    assert json.loads(r.output)["agreement"]["passed"] is True
    r = invoke("annotate", "agreement", imported, "--tolerance", "7", "--report-format", "json")
    assert json.loads(r.output)["agreement"]["boundaries"]["agreement"] == 1.0


def test_agreement_without_two_annotators_fails(versions):
    r = invoke("annotate", "agreement", versions / "v2")
    assert r.exit_code == 1
    assert "agreement: no episode has success labels from two annotators" in r.output


# --------------------------------------------------------------------------- adjudication and filter


@pytest.fixture(scope="module")
def adjudicated(versions):
    out = versions / "v3-adj"
    r = invoke("annotate", "import", versions / "v2", FIXTURE, "-o", out, "--adjudicator", "carol@example.com")
    assert r.exit_code == 0, r.output
    return out


def test_adjudicator_settles_disagreements(adjudicated):
    six = sidecar.read(adjudicated, "episode_000006")
    assert six["success"] == {"value": False, "set_by": "adjudicated", "by": ["carol@example.com"]}
    assert six["annotators"]["carol@example.com"]["adjudicator"] is True
    # No adjudicator label on episode 7 (carol did not annotate it): A and B agree.
    assert sidecar.read(adjudicated, "episode_000007")["success"]["set_by"] == "annotator"
    r = invoke("annotate", "import", adjudicated, FIXTURE, "-o", adjudicated.parent / "x", "--adjudicator", "dave")
    assert r.exit_code == 2 and "--adjudicator dave: no annotation in" in r.output


def test_filter_ranks_adjudicated_over_metadata_over_machine(versions, adjudicated):
    from democli.pipeline.filter import filter_episodes

    meta = {i: make_episode(5, i)[0].metadata for i in range(8)}
    assert meta[6]["success"] is True  # the operator said success; the adjudicator says failure
    q = filter_episodes(adjudicated, drop_bottom=0.0, run=RUN).quality["episodes"]
    six = q["episode_000006"]
    assert (six["success"], six["success_source"]) == (False, "annotation")
    assert (six["failure_mode"], six["label"]) == ("grasp_slip", "intended_failure")
    # A machine proposal never outranks the metadata.
    machine = filter_episodes(versions / "v2", drop_bottom=0.0, run=RUN).quality["episodes"]
    assert {e["success_source"] for e in machine.values()} == {"metadata"}


def test_split_stratifies_by_annotated_success(adjudicated):
    from democli.pipeline.split import split

    res = split(adjudicated, stratify_by="success", group_by="", run=RUN)
    assert res.report["split"]["success_from_annotations"] == 8
    strata = json.dumps(res.report["split"]["strata"])
    assert "success=false" in strata and "success=true" in strata


# --------------------------------------------------------------------------- Label Studio round trip


@pytest.fixture(scope="module")
def ls_export(versions):
    out = versions / "ls"
    r = invoke("annotate", "export", versions / "v2", "--label-studio", "-o", out, "--workers", "2")
    assert r.exit_code == 0, r.output
    return out


def test_export_writes_tasks_config_and_one_video_per_episode(versions, ls_export):
    import av

    tasks = json.loads((ls_export / "tasks.json").read_text())
    assert [t["data"]["episode"] for t in tasks] == [f"episode_{i:06d}" for i in range(8)]
    config = (ls_export / "labeling_config.xml").read_text()
    assert '<TimelineLabels name="subtasks" toName="video">' in config and 'frameRate="10"' in config
    for t in tasks:
        eid = t["data"]["episode"]
        assert t["data"]["video"] == f"/data/local-files/?d=videos/{eid}.mp4"
        with av.open(str(ls_export / "videos" / f"{eid}.mp4")) as c:
            s = c.streams.video[0]
            frames = sum(1 for _ in c.decode(s))
            assert (s.codec_context.name, s.width, s.height) == ("h264", 192, 96)
        assert frames == t["data"]["frames"] == make_episode(5, int(eid[-6:]))[0].frames
        assert t["predictions"][0]["model_version"] == "democli annotate auto"
    r = invoke("annotate", "export", versions / "v2", "-o", versions / "nope")
    assert r.exit_code == 2 and "name the target format: --label-studio" in r.output
    # Rendered on two workers or in-process: the same bytes.
    again = versions / "ls-serial"
    pipe.export_label_studio(versions / "v2", out=again, run=RUN)
    for p in sorted(ls_export.rglob("*")):
        if p.is_file():
            assert p.read_bytes() == (again / p.relative_to(ls_export)).read_bytes(), p.name


def test_accepted_predictions_round_trip_to_the_same_segments(versions, ls_export, tmp_path):
    # What Label Studio exports when an annotator accepts the pre-annotation unchanged.
    tasks = json.loads((ls_export / "tasks.json").read_text())
    exported = [
        {
            "id": n + 1,
            "data": t["data"],
            "annotations": [
                {"id": 500 + n, "completed_by": 9, "was_cancelled": False, "result": t["predictions"][0]["result"]}
            ],
        }
        for n, t in enumerate(tasks)
    ]
    path = tmp_path / "export.json"
    path.write_text(json.dumps(exported), encoding="utf-8")
    res = pipe.import_label_studio(versions / "v2", path, out=tmp_path / "v", run=RUN)
    for doc in res.annotations.values():
        mine = doc["annotators"]["user_9"]
        assert mine["segments"] == doc["proposal"]["segments"]
        assert mine["success"] == doc["proposal"]["success"]
        assert doc["success"]["set_by"] == "annotator" and doc["segments_set_by"] == "annotator"


def test_label_studio_refusals_name_the_place(versions, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"tasks": []}))
    r = invoke("annotate", "import", versions / "v2", bad, "-o", tmp_path / "o")
    assert r.exit_code == 2 and "a Label Studio JSON export is a list of tasks" in r.output
    stray = json.loads(FIXTURE.read_text())
    stray[0]["annotations"][0]["result"][0]["value"]["timelinelabels"] = ["wave"]
    bad.write_text(json.dumps(stray))
    r = invoke("annotate", "import", versions / "v2", bad, "-o", tmp_path / "o")
    assert r.exit_code == 2 and "sub-task labels ['wave'] are not in the contract's annotation.subtasks" in r.output
    with pytest.raises(InputError, match="timeline range"):
        labelstudio.parse_export(
            [
                {
                    "id": 1,
                    "data": {"episode": "e"},
                    "annotations": [
                        {
                            "id": 2,
                            "completed_by": 1,
                            "result": [
                                {
                                    "from_name": "subtasks",
                                    "type": "timelinelabels",
                                    "value": {"ranges": [{"start": 0, "end": 3}], "timelinelabels": ["reach"]},
                                }
                            ],
                        }
                    ],
                }
            ],
            "x.json",
        )


# Label Studio's own code (label-studio-sdk) checks the config, the tasks and this fixture in
# `make test-interop` (interop/check_labelstudio.py), in a venv of its own.


# --------------------------------------------------------------------------- exports carry them


def test_exports_carry_annotations(adjudicated, tmp_path):
    import h5py
    import pyarrow.parquet as pq

    from democli.pipeline.export import export

    export(adjudicated, to="robomimic", out=tmp_path / "rm", run=RUN)
    with h5py.File(next((tmp_path / "rm").rglob("*.hdf5")), "r") as f:
        demos = {f[f"data/{d}"].attrs["democli_episode"]: f[f"data/{d}"] for d in f["data"]}
        six = demos["episode_000006"]
        assert (bool(six.attrs["success"]), six.attrs["success_source"]) == (False, "annotation")
        assert six["rewards"][-1] == 0.0 and six.attrs["failure_mode"] == "grasp_slip"
        assert json.loads(six.attrs["subtasks"])[0]["label"] == "reach"
    export(adjudicated, to="lerobot", out=tmp_path / "lr", run=RUN)
    table = pq.read_table(next((tmp_path / "lr" / "meta" / "episodes").rglob("*.parquet"))).to_pylist()
    row = table[6]
    assert (row["annotation/success"], row["annotation/success_source"]) == (False, "annotation")
    export(adjudicated, to="rlds", out=tmp_path / "rlds", run=RUN)
    features = json.loads(next((tmp_path / "rlds").rglob("features.json")).read_text())
    meta = features["featuresDict"]["features"]["episode_metadata"]["featuresDict"]["features"]
    assert {"success_source", "failure_mode", "subtasks"} <= set(meta)


def test_exports_without_annotations_have_no_annotation_fields(versions, tmp_path):
    import h5py

    from democli.exporters.check import SourceEpisodes
    from democli.pipeline.export import export

    export(versions / "v1", to="robomimic", out=tmp_path / "rm", run=RUN)
    with h5py.File(next((tmp_path / "rm").rglob("*.hdf5")), "r") as f:
        attrs = f["data/demo_0"].attrs
        assert not {"success_source", "subtasks", "subtasks_set_by"} & set(attrs)
        # the metadata's own success label travels (three-valued: absent when unknown)
        meta = SourceEpisodes(versions / "v1").frames(attrs["democli_episode"]).metadata
        assert isinstance(meta.get("success"), bool) and attrs["success"] == meta["success"]


def test_cli_help_lists_the_subcommands():
    r = invoke("annotate", "--help")
    assert r.exit_code == 0
    for name in ("auto", "export", "import", "agreement"):
        assert name in r.output
