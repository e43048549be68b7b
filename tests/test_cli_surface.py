"""The everyday terminal surface: rule explanations, finding lines, counts that agree, hints."""

from __future__ import annotations

from typer.testing import CliRunner

from democli.cli.app import app

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_rules_code_explains_what_why_thresholds_example_and_silencing():
    r = invoke("rules", "v103")
    assert r.exit_code == 0
    assert r.output == (
        "V103 values.saturation (default severity warning, episode rule)\n"
        "\n"
        "A continuous key sits at a bound of its range for more than quality.saturation_fraction\n"
        "of an episode's samples in some dimension: the signal was clipped.\n"
        "\n"
        "With a per-dimension range each dimension is judged against its own bounds.\n"
        "A teleoperation device at its limit, or a controller clamping commands, hides the\n"
        'operator\'s intent. Binary and discrete keys (grippers) are never "saturated".\n'
        "\n"
        "Thresholds: contract quality.saturation_fraction.\n"
        "Example: tests/rules/V103.py holds an episode that fails this rule and one that passes.\n"
        "Silence: in the contract, rules: {V103: off} (or another severity: error, warning, info);\n"
        "  for one run, --ignore V103 (or --select to keep only some codes).\n"
    )


def test_rules_code_keeps_the_docstrings_own_example():
    out = invoke("rules", "Q202").output
    assert "Bad: task_variant=pick_mug,object_id=mug_2 holds 3 episodes with min_per_cell: 10.\n" in out
    assert "Example:" not in out
    assert "Thresholds: contract coverage.axes, contract coverage.min_per_cell.\n" in out


def test_rules_list_prints_whole_summaries_without_markup():
    from democli.checks import REGISTRY

    lines = invoke("rules").output.splitlines()
    assert len(lines) == len(REGISTRY)
    assert not any("``" in line for line in lines)
    c102 = next(line for line in lines if line.startswith("C102"))
    assert c102.endswith(
        "quality.cameras.video_tolerance_s (1e-4 s, lerobot's tolerance_s default): "
        "the check lerobot runs when it decodes."
    )
    # a summary is the docstring's first paragraph, whole: it ends a sentence
    assert all(r.summary.endswith((".", ")", ":")) for r in REGISTRY.values()), [
        c for c, r in REGISTRY.items() if not r.summary.endswith((".", ")", ":"))
    ]


def test_rules_unknown_code():
    r = invoke("rules", "V199")
    assert r.exit_code == 2
    assert r.output == "Error: no rule V199\n  democli rules lists the codes\n"


import pytest  # noqa: E402


@pytest.fixture(scope="module")
def small_faulty(tmp_path_factory):
    """12 synthetic episodes with injected faults (seed 11): nine findings with known text."""
    from democli.synth import synthesize

    out = tmp_path_factory.mktemp("small") / "raw"
    synthesize(out, episodes=12, seed=11, faults="all", workers=1)
    return out


LINES = [
    "{p}/episode_000001.h5:episode_000001:41-42 T102 gap of 0.299 s (3.0 periods; limit 2) at frames 41-42",
    "{p}/episode_000002.h5:episode_000002:48-54 T105 capture time of image_wrist is up to 47.4 ms off the "
    "control tick at frames 48-54 (limit 15 ms)",
    "{p}/episode_000003.h5:episode_000003:- M101 metadata is not valid JSON: Expecting property name enclosed "
    "in double quotes: line 1 column 2 (char 1)",
    "{p}/episode_000004.h5:episode_000004:64-66 V101 18 NaN values in actions/delta_ee at frames 64-66",
    "{p}/episode_000005.h5:episode_000005:120-124 V105 quaternion norm of observations/ee_pose off 1 by up to "
    "0.5 at frames 120-124",
    "{p}/episode_000008.h5:episode_000008:- T108 the control rate is 30.08 Hz; the contract says 10 Hz",
    "{p}/episode_000009.h5:episode_000009:24-28 V102 values outside [-3.2, 3.2] in observations/joint_positions "
    "at frames 24-28 (dimension 2; largest magnitude 3.5)",
    "{p}/episode_000010.h5:episode_000010:- F104 actions/gripper has 147 frames, the episode has 148",
    "{p}/episode_000011.h5:episode_000011:- S103 observations/joint_positions is float64, the contract says float32",
]
SUMMARY = (
    "validate: 12 episodes checked, 6 with errors, 3 with warnings, 9 findings (contract tabletop-pick-place 1.0.0)\n"
)


def test_findings_are_lines_by_default(small_faulty):
    r = invoke("validate", small_faulty, "-j", "0")
    assert r.exit_code == 1
    assert r.stdout == "\n".join(LINES).format(p=small_faulty.as_posix()) + "\n" + SUMMARY


def test_statistics_counts_per_code(small_faulty):
    r = invoke("validate", small_faulty, "-j", "0", "--statistics", "--select", "V,T")
    assert r.stdout == (
        "1  T102  warning  time.gap\n"
        "1  T105  warning  time.capture_skew\n"
        "1  T108  warning  time.control_rate\n"
        "1  V101  error    values.nan_inf\n"
        "1  V102  error    values.out_of_range\n"
        "1  V105  error    values.quaternion_invalid\n"
        "validate: 12 episodes checked, 3 with errors, 3 with warnings, 6 findings "
        "(contract tabletop-pick-place 1.0.0)\n"
    )


def test_lines_of_a_version_name_its_episode_files(small_faulty, tmp_path):
    v1 = tmp_path / "v1"
    assert invoke("validate", small_faulty, "-o", v1, "-j", "0", "--report-file", tmp_path / "r.txt").exit_code == 0
    r = invoke("clean", v1, "-j", "0", "--select", "V101", "--fail-on", "none")
    assert r.stdout.splitlines()[0].startswith(f"{v1.as_posix()}/episodes/episode_000004.h5:episode_000004:")


def test_table_off_a_terminal_is_plain_aligned_text(small_faulty, tmp_path):
    target = tmp_path / "r.txt"
    r = invoke("validate", small_faulty, "-j", "0", "--report-format", "table", "--report-file", target)
    assert r.stdout == SUMMARY
    text = target.read_text()
    assert not any(ch in text for ch in "┃━│─┏┡╇")
    lines = text.splitlines()
    assert lines[:3] == ["Findings by rule", "code  severity  findings  episodes", "F104  error     1         1"]
    long = next(line for line in lines if line.startswith("V102  episode_"))  # never wrapped, aligned
    assert long.endswith("at frames 24-28 (dimension 2; largest magnitude 3.5)")
    header = next(line for line in lines if line.startswith("code  episode"))
    assert long.index("observations/joint_positions") == header.index("key")
    # a pipe gets the same plain text as the file
    assert invoke("validate", small_faulty, "-j", "0", "--report-format", "table").stdout == text
    assert text.endswith(SUMMARY)


def test_github_annotations_attach_to_the_episode_file(small_faulty):
    r = invoke("validate", small_faulty, "-j", "0", "--report-format", "github", "--select", "V101")
    p = small_faulty.as_posix().replace(":", "%3A").replace(",", "%2C")
    assert r.stdout.splitlines()[0] == (
        f"::error file={p}/episode_000004.h5,title=V101::episode_000004 "
        "actions/delta_ee frames 64-66: 18 NaN values in actions/delta_ee at "
        "frames 64-66"
    )


# Top-level keys of every JSON report and sidecar at schema 1: a change here needs REPORT_SCHEMA bumped.
STAGE_KEYS = {"schema", "democli", "stage", "contract", "episodes", "counts", "findings"}
REPORT_KEYS = {
    "validate": STAGE_KEYS | {"input_format"},
    "clean": STAGE_KEYS | {"checks", "clock", "dataset_errors", "drop_on", "removed", "repair", "repaired"},
    "trim": STAGE_KEYS | {"trim"},
    "dedup": STAGE_KEYS | {"dedup", "exact_resolution", "keep", "near_threshold", "skipped"},
    "filter": STAGE_KEYS | {"filter"},
    "split": STAGE_KEYS | {"split"},
    "normalize": STAGE_KEYS | {"normalize"},
    "export": STAGE_KEYS | {"export", "not_carried", "verified"},
    "probe": STAGE_KEYS | {"probe"},
    "annotate-auto": STAGE_KEYS | {"annotate"},
    "append": STAGE_KEYS | {"input_format"},
    "merge": STAGE_KEYS | {"merge"},
}
SIDECAR_KEYS = {
    "removed.json": {"schema", "stage", "removed"},
    "quality.json": {
        "schema",
        "democli",
        "weights",
        "drop_bottom",
        "keep_failures",
        "episodes",
        "operators",
        "unknown_operators",
        "score_basis",
        "coverage",
    },
    "splits.json": {"schema", "democli", "counts", "episodes", "policy", "seed"},
    "stats.json": {
        "schema",
        "democli",
        "episode_count",
        "episodes",
        "features",
        "images",
        "quantiles",
        "zero_variance",
        "zero_variance_policy",
    },
    "trim.json": {"schema", "stage", "inside", "keep_pause_s", "episodes"},
}
# democli report --report-format json: the figures' document
DOCUMENT_KEYS = {
    "schema",
    "democli",
    "version",
    "contract",
    "summary",
    "findings",
    "histograms",
    "workspace",
    "coverage",
    "operators",
    "quality",
    "splits",
    "normalization",
    "probe",
}
ANNOTATION = """
annotation:
  subtasks: [reach, grasp, transport, place]
  success:
    gripper: gripper
    open_at_end: true
"""


def _fail_two_episodes(raw):
    """Two fault-free episodes of the operator with the most become untagged failures: filter drops
    them, so that operator's success rate is under min_operator_success over the episodes filter
    scored (Q201), and not over the ones it kept. Returns that operator."""
    import json

    import h5py

    faulty = {f["episode"] for f in json.loads((raw / "faults.json").read_text())["faults"]}
    by_op: dict[str, list] = {}
    for path in sorted(raw.glob("episode_*.h5")):
        if path.stem not in faulty:
            with h5py.File(path, "r") as f:
                by_op.setdefault(json.loads(f.attrs["metadata"])["operator_id"], []).append(path)
    op = max(sorted(by_op), key=lambda o: len(by_op[o]))
    for path in by_op[op][:2]:
        with h5py.File(path, "r+") as f:
            md = json.loads(f.attrs["metadata"])
            md["success"] = False
            md.pop("failure_mode", None)
            f.attrs["metadata"] = json.dumps(md)
    (raw.parent / "failed_operator.txt").write_text(op)
    return op


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """Every stage that writes a report or a sidecar, once, on 30 synthetic episodes with every
    kind of fault (seed 7) and two failed episodes of one operator: validate, clean (with make dataset's repairs), trim, dedup, filter,
    split, normalize, export, probe, annotate auto, append (3 new episodes) and merge."""
    from importlib import resources

    from democli.pipeline import RunOptions
    from democli.pipeline import annotate
    from democli.pipeline.append import append
    from democli.pipeline.clean import clean
    from democli.pipeline.dedup import dedup
    from democli.pipeline.export import export
    from democli.pipeline.filter import filter_episodes
    from democli.pipeline.merge import merge
    from democli.pipeline.normalize import normalize
    from democli.pipeline.probe import probe
    from democli.pipeline.split import split
    from democli.pipeline.trim import trim
    from democli.pipeline.validate import validate
    from democli.synth import synthesize

    run = RunOptions(workers=2, cache_dir=None)
    base = tmp_path_factory.mktemp("chain")
    contract = resources.files("democli").joinpath("contracts", "tabletop-pick-place.yaml").read_text("utf-8")
    synthesize(base / "raw", episodes=30, seed=7, faults="all", workers=2)
    _fail_two_episodes(base / "raw")
    synthesize(base / "batch", episodes=3, seed=8, faults="none", workers=1)
    for folder in ("raw", "batch"):  # annotate auto needs the contract's annotation block
        (base / folder / "contract.yaml").write_text(contract + ANNOTATION, encoding="utf-8")
    validate(base / "raw", out=base / "v1", run=run)
    clean(base / "v1", out=base / "v2", repairs=("quaternions", "resample", "retime"), run=run)
    trim(base / "v2", out=base / "v2-trim", run=run)
    dedup(base / "v2", out=base / "v3", run=run)
    filter_episodes(base / "v3", out=base / "v4", run=run)
    split(base / "v4", out=base / "v5", run=run)
    normalize(base / "v5", out=base / "v6", run=run)
    export(base / "v6", to="robomimic", out=base / "export", run=run)
    probe(base / "v6", out=base / "probe", epochs=3, run=run)
    annotate.auto(base / "v6", out=base / "annotated", run=run)
    append(base / "v6", base / "batch", out=base / "appended", id_prefix="new_", run=run)
    merge([base / "v6", base / "v2-trim"], out=base / "merged", run=run)
    return base


def test_json_reports_carry_the_schema_and_their_shape_is_pinned(chain):
    import json

    from democli.report import REPORT_SCHEMA

    assert REPORT_SCHEMA == 1
    written = {
        "validate": "v1",
        "clean": "v2",
        "trim": "v2-trim",
        "dedup": "v3",
        "filter": "v4",
        "split": "v5",
        "normalize": "v6",
        "export": "export",
        "probe": "probe",
        "annotate-auto": "annotated",
        "append": "appended",
        "merge": "merged",
    }
    assert set(written) == set(REPORT_KEYS)
    for stage, folder in written.items():
        report = json.loads((chain / folder / "reports" / f"{stage}.json").read_text())
        assert report["schema"] == REPORT_SCHEMA, stage
        assert set(report) == REPORT_KEYS[stage], f"{stage}'s report changed shape: bump REPORT_SCHEMA"
        assert set(report["episodes"]) == {
            "checked",
            "with_errors",
            "with_warnings",
            "dataset_errors",
            "dataset_warnings",
            "kept",
            "removed",
        }, stage
    seen = set()
    for folder in sorted(p for p in chain.iterdir() if (p / "dataset.json").is_file()):
        for name, keys in SIDECAR_KEYS.items():
            if (folder / name).is_file():
                doc = json.loads((folder / name).read_text())
                assert doc["schema"] == REPORT_SCHEMA, f"{folder.name}/{name}"
                assert set(doc) == keys, f"{folder.name}/{name} changed shape: bump REPORT_SCHEMA"
                seen.add(name)
    assert seen == set(SIDECAR_KEYS)  # every sidecar was written and checked somewhere
    removed = json.loads((chain / "v2" / "removed.json").read_text())
    assert removed["stage"] == "clean" and removed["removed"]
    r = invoke("report", chain / "v6", "--report-format", "json", "-j", "0")
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["schema"] == REPORT_SCHEMA and set(doc) == DOCUMENT_KEYS, "the report document changed shape"


def test_episode_listing_and_nearest_ids(small_faulty, tmp_path):
    v1, v2 = tmp_path / "v1", tmp_path / "v2"
    invoke("validate", small_faulty, "-o", v1, "-j", "0", "--report-file", tmp_path / "r.txt")
    invoke("clean", v1, "-o", v2, "-j", "0", "--report-file", tmp_path / "r2.txt")
    r = invoke("info", v2, "--episodes")
    assert r.exit_code == 0
    lines = r.output.splitlines()
    assert lines[0] == "id              frames  duration_s  task         operator  success  split"
    assert lines[1] == "episode_000000  88      8.697       pick_mug     op1       true     -"
    assert [line.split()[0] for line in lines[1:]] == [
        "episode_000000",
        "episode_000001",
        "episode_000002",
        "episode_000006",
        "episode_000007",
        "episode_000008",
    ]
    assert invoke("show", v2, "--list").output == r.output
    r = invoke("show", v2, "episode_000004")  # clean removed it (NaN actions)
    assert r.exit_code == 2
    assert r.output == (
        f"Error: {v2} has no episode 'episode_000004'; nearest: episode_000002, episode_000006, "
        "episode_000001\n"
        f"  democli show {v2} --list lists its episodes; democli diff OLDER {v2} says which stage "
        "removed one and why\n"
    )
    r = invoke("info", small_faulty, "--episodes")
    assert r.exit_code == 2 and r.output.startswith(f"Error: {small_faulty} is not a version folder")


def test_workers_below_zero_refused(small_faulty):
    r = invoke("validate", small_faulty, "--workers", "-3")
    assert r.exit_code == 2
    assert r.output == "Error: --workers must be 0 (in-process) or more; got -3\n"


def test_a_report_without_contract_says_so():
    from democli.report import summary_line

    report = {
        "stage": "dedup",
        "contract": {"name": "(none)", "version": "-", "sha256": None},
        "episodes": {"checked": 4, "with_errors": 0, "with_warnings": 1},
        "findings": [{}],
    }
    assert summary_line(report) == "dedup: 4 episodes checked, 0 with errors, 1 with warnings, 1 finding (no contract)"


def test_every_help_ends_with_exit_codes_and_commands_come_in_pipeline_order():
    from democli.cli.reference import commands

    for args in commands():
        out = runner.invoke(app, args + ["--help"], env={"COLUMNS": "100"}).output
        assert "\n  Exit codes:\n    0  " in out, args
        tail = out.split("\n  Exit codes:\n", 1)[1]
        assert "usage or input error" in tail, args
    out = invoke("clean", "--help").output
    assert out.endswith(
        "  Exit codes:\n    0  done (with -o: OUT is complete, whatever was found)\n"
        "    1  without -o: a finding reached --fail-on\n    2  usage or input error\n\n"
        "  Examples:\n    democli clean build/01-validate -o build/02-clean\n"
        "    democli clean build/01-validate --statistics\n"
    )
    assert "--report-format lines|table|json|junit|github" in out
    listed = [
        line.split()[0]
        for line in invoke("--help").output.split("Commands:\n", 1)[1].splitlines()
        if line.startswith("  ") and not line.startswith("   ")
    ]
    stages = ["validate", "clean", "trim", "dedup", "merge", "filter", "split", "normalize", "export"]
    assert [n for n in listed if n in stages] == stages and listed[: len(stages)] == stages
    assert "--install-completion" in invoke("--help").output
    root = runner.invoke(app, ["--help"], env={"COLUMNS": "100"}).output
    assert "    validate -> clean [-> trim] -> dedup [-> merge] -> filter -> split -> normalize -> export\n" in root
    assert "\n  Exit codes (each command's --help has its own):\n    0  done\n" in root
    assert "\n  Examples:\n    democli validate ./data --contract my-contract.yaml\n" in root


def test_metavars_name_the_choices():
    from democli.exporters import names

    def option_line(args, option):
        out = runner.invoke(app, args + ["--help"], env={"COLUMNS": "100"}).output
        return next(line.split()[:2] for line in out.splitlines() if line.strip().startswith(option + " "))

    assert option_line(["export"], "--to") == ["--to", "|".join(names())]
    cases = {
        ("clean", "--drop-on"): "error|warning",
        ("dedup", "--keep"): "first|best",
        ("export", "--split-layout"): "single|separate",
        ("export", "--codec"): "libsvtav1|h264",
        ("probe", "--backend"): "auto|numpy|torch",
        ("report", "--report-format"): "table|json",
        ("annotate agreement", "--report-format"): "table|json",
        ("contract infer", "--input-format"): "auto|canonical|grouped|robomimic|aloha|lerobot|rlds|diffusion-policy",
        ("validate", "--report-format"): "lines|table|json|junit|github",
        ("merge", "--map"): "NAME=FILE",
    }
    for (command, option), metavar in cases.items():
        assert option_line(command.split(), option) == [option, metavar], (command, option)
    # the choices each names are the ones it accepts
    r = invoke("dedup", "x", "--keep", "last")
    assert r.exit_code == 2 and "first" in r.output and "best" in r.output


def test_exit_codes_in_help_say_what_exit_1_means():
    out = runner.invoke(app, ["export", "--help"], env={"COLUMNS": "100"}).output
    assert "\n    1  --verify: the consumer read values unlike the source\n" in out
    out = runner.invoke(app, ["log", "--help"], env={"COLUMNS": "100"}).output
    assert "\n    1  a parent is missing or was rewritten after its child was made\n" in out


def test_info_examples_are_cut_with_an_ellipsis():
    from democli.summary import clip

    assert clip("a" * 90) == "a" * 90
    assert clip("word " * 30) == ("word " * 18).rstrip()[:89].rstrip() + "…"
    assert len(clip("x" * 200)) == 90 and clip("x" * 200).endswith("…")
    assert clip("two\nlines") == "two lines"


def test_a_raw_stream_finding_is_drawn_at_its_time_not_the_last_control_frame():
    import numpy as np

    from democli.visual.show import span

    data = {
        "t": np.arange(100) / 10.0,  # 10 Hz control clock, 10 s
        "raw_t": {"raw/force": np.arange(1000) / 100.0},
    }  # 100 Hz raw stream
    t106 = {"code": "T106", "key": "raw/force", "frames": [449, 460]}  # samples at 4.49-4.60 s
    assert span(data, t106) == (44, 46)
    assert span(data, {"code": "V101", "key": "actions/delta_ee", "frames": [17, 19]}) == (17, 19)
    assert span(data, {"code": "V101", "key": "actions/delta_ee", "frames": [95, 140]}) == (95, 99)


def test_no_two_commands_disagree_about_a_count(chain):
    """validate, filter, info, report, summary and status on one chain: episodes checked, with
    errors and with warnings, the flagged operators, episodes per operator and per split are
    the same numbers wherever they are printed."""
    import json
    import re
    from collections import Counter

    def run(*args):
        r = invoke(*args)
        assert r.exit_code in (0, 1), (args, r.output)
        return r.stdout

    def report_of(folder, stage):
        return json.loads((chain / folder / "reports" / f"{stage}.json").read_text())

    def info_counts(folder, stage):
        line = next(x for x in run("info", chain / folder, "--plain").splitlines() if x.startswith(f"  {stage} "))
        m = re.fullmatch(rf"  {stage} +(\d+) checked: (\d+) with errors, (\d+) with warnings(?: \((.*)\))?", line)
        assert m, line
        return (int(m[1]), int(m[2]), int(m[3]), m[4])

    def fact(folder, name):
        line = next(x for x in run("info", chain / folder, "--plain").splitlines() if x.startswith(f"  {name} "))
        return line[len(f"  {name} ") :].strip()

    doc = json.loads(run("report", chain / "v6", "--report-format", "json", "-j", "0"))
    staged = {s["stage"]: s["episodes"] for s in doc["findings"]["stages"]}
    summary = run("summary", chain / "v6").splitlines()

    # validate: a report-only run, the version's report, info, the report page and the run summary
    e = report_of("v1", "validate")["episodes"]
    asked = json.loads(run("validate", chain / "raw", "--report-format", "json", "-j", "2", "--no-cache"))
    assert asked["episodes"] == e and asked["counts"] == report_of("v1", "validate")["counts"]
    assert e["with_errors"] > 0 and e["with_warnings"] > 0  # the faults are there to count
    assert info_counts("v1", "validate")[:3] == (e["checked"], e["with_errors"], e["with_warnings"])
    assert staged["validate"] == e
    line = next(x for x in summary if x.startswith("  validate "))
    assert line.endswith(
        f"{e['checked']} episodes   {e['with_errors']} with errors, {e['with_warnings']} with warnings"
    )

    # filter: its warnings are dataset-level (Q201 operators, Q202 coverage cells) and counted as such
    rep = report_of("v4", "filter")
    asked = json.loads(run("filter", chain / "v3", "--report-format", "json", "-j", "2", "--no-cache"))
    assert asked["episodes"] == rep["episodes"] and asked["filter"] == rep["filter"]
    dataset_warnings = [f for f in rep["findings"] if f["episode"] is None and f["severity"] == "warning"]
    assert dataset_warnings and rep["episodes"]["dataset_warnings"] == len(dataset_warnings)
    checked, errs, warns, extra = info_counts("v4", "filter")
    assert (checked, errs, warns) == (rep["episodes"]["checked"], 0, 0)
    assert extra == f"{len(dataset_warnings)} dataset-level warnings"
    assert staged["filter"] == rep["episodes"]

    # operators: Q201's, the filter's table, info's and the report's are one set
    q201 = {re.match(r"operator (\S+):", f["message"])[1] for f in rep["findings"] if f["code"] == "Q201"}
    failed = (chain / "failed_operator.txt").read_text()
    assert failed in q201 and rep["filter"]["removed"]["failure"] == 2
    # over the episodes filter kept, that operator's success rate is 100%: a table computed there
    # (the report's, before) flagged fewer operators than Q201 and info did
    from democli.contract import load_contract
    from democli.stages.filter import operator_report

    c = load_contract(chain / "v6" / "contract.yaml")
    kept = [{**q, "id": eid} for eid, q in json.loads((chain / "v6" / "quality.json").read_text())["episodes"].items()]
    assert operator_report(kept, c.min_operator_success, c.max_duration_variance)[failed]["success_rate"] == 1.0
    assert {op for op, r in rep["filter"]["operators"].items() if r["flags"]} == q201
    assert doc["operators"]["flagged"] == sorted(q201)
    assert {op for op, r in doc["operators"]["rows"].items() if r["flags"]} == q201
    flagged_text = ", ".join(sorted(q201))
    assert fact("v6", "operators").startswith(f"{flagged_text} flagged by filter over the ")
    table = run("report", chain / "v6", "-j", "0").splitlines()
    assert next(x for x in table if x.startswith("  operators ")) == "  operators  " + fact("v6", "operators")

    # episodes, per operator and per split: the manifest, info, info --episodes, the report, summary
    manifest = json.loads((chain / "v6" / "dataset.json").read_text())
    rows = [x.split() for x in run("info", chain / "v6", "--episodes").splitlines()[1:]]
    n = len(manifest["episodes"])
    assert len(rows) == n == doc["summary"]["episodes"]
    assert fact("v6", "episodes").startswith(f"{n} (")
    assert next(x for x in summary if x.startswith("  normalize ")).endswith(f" {n} episodes")
    assert doc["summary"]["by_operator"] == dict(Counter(r[4] for r in rows if r[4] != "-"))
    splits = json.loads((chain / "v6" / "splits.json").read_text())["counts"]
    assert dict(Counter(r[6] for r in rows)) == {k: v for k, v in splits.items() if v}
    assert doc["summary"]["by_split"] == doc["splits"]["counts"] == dict(sorted(splits.items()))
    in_order = ", ".join(f"{k} {splits[k]}" for k in ("train", "val", "test"))
    assert fact("v6", "splits") == in_order
    assert next(x for x in summary if x.startswith("  splits ")) == "  splits     " + in_order

    # status: every version of the chain, each once, up to date
    versions = sorted(p.name for p in chain.iterdir() if (p / "dataset.json").is_file())
    lines = run("status", chain).splitlines()
    assert [x.split()[0].rsplit("/", 1)[1] for x in lines[:-1]] == versions
    assert all(x.endswith("up to date") for x in lines[:-1])
    assert lines[-1] == f"all {len(versions)} versions up to date"


def test_a_stage_run_without_a_contract_says_so(tmp_path):
    """dedup's summary line on a folder with no contract: '(no contract)', not '(contract (none) -)'."""
    from democli.synth import synthesize

    raw = tmp_path / "raw"
    synthesize(raw, episodes=3, seed=1, faults="none", workers=1)
    (raw / "contract.yaml").unlink()
    r = invoke("dedup", raw, "-j", "0")
    assert r.exit_code == 0, r.output
    assert (
        r.output.splitlines()[-1]
        == "dedup: 3 episodes checked, 0 with errors, 0 with warnings, 0 findings (no contract)"
    )
