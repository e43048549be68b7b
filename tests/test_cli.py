"""The CLI end to end: exact messages and exit codes at the one error boundary."""

from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ET

import pytest
from typer.testing import CliRunner

from democli.cli.app import app

from conftest import CONTRACT, ROOT

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_missing_folder(tmp_path):
    r = invoke("validate", tmp_path / "nope")
    assert r.exit_code == 2
    assert r.output == f"Error: {tmp_path / 'nope'}: no such file or folder\n"


def test_empty_folder(tmp_path):
    (tmp_path / "contract.yaml").write_text(CONTRACT.read_text())
    r = invoke("validate", tmp_path)
    assert r.exit_code == 2
    assert r.output == (
        f"Error: {tmp_path}: no episode files found (looked for *.h5 and *.hdf5)\n"
        "  point democli at the folder that holds the episode files\n"
    )


def test_no_contract(tmp_path, clean_sample):
    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(next(clean_sample.glob("*.h5")), data / "ep.h5")
    r = invoke("validate", data)
    assert r.exit_code == 2
    assert r.output.startswith(
        f"Error: no contract for {data}: pass --contract PATH or put a contract.yaml in the folder\n"
    )


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda t: t.replace("control_hz: 10", "control_hz: ten"),
            "{p}:4: control_hz: expected a number, got a string",
        ),
        (
            lambda t: t + "colour: blue\n",
            "{p}:54: colour: unknown key 'colour'; expected one of: contract, version, "
            "robot, control_hz, duration_s, timestamps, cameras, observations, actions, "
            "metadata, quality, coverage, split, normalize, export, rules, card, annotation",
        ),
        (
            lambda t: t.replace(
                "robot: {platform: franka-panda, end_effector: parallel-jaw}",
                "robot: {platform: franka-panda, end_effector: parallel-jaw",
            ),
            "{p}:4: YAML syntax error: expected ',' or '}}', but got ':' (while parsing a flow mapping started on line 3)",
        ),
    ],
)
def test_bad_contract_exact_messages(tmp_path, clean_sample, edit, message):
    bad = tmp_path / "bad.yaml"
    bad.write_text(edit(CONTRACT.read_text()))
    r = invoke("validate", clean_sample, "--contract", bad)
    assert r.exit_code == 2
    assert r.output == "Error: " + message.format(p=bad) + "\n"
    r = invoke("contract", "check", bad)
    assert r.exit_code == 2
    assert r.output == "Error: " + message.format(p=bad) + "\n"


def test_contract_check_prints_normalised_form():
    r = invoke("contract", "check", CONTRACT)
    assert r.exit_code == 0
    assert "control_hz: 10.0\n" in r.output
    assert r.output.rstrip().splitlines()[-1].startswith("# sha256: ")


def test_existing_out_refused_then_forced(tmp_path, clean_sample):
    out = tmp_path / "v1"
    assert invoke("validate", clean_sample, "-o", out, "--workers", "0").exit_code == 0
    r = invoke("validate", clean_sample, "-o", out, "--workers", "0")
    assert r.exit_code == 2
    assert r.output == f"Error: {out} already exists\n  pass --force to replace it, or choose another -o\n"
    assert invoke("validate", clean_sample, "-o", out, "--workers", "0", "--force").exit_code == 0


def test_exit_codes_report_only_and_with_out(tmp_path, faulty_sample, clean_sample):
    assert invoke("validate", clean_sample, "--workers", "2").exit_code == 0
    assert invoke("validate", faulty_sample, "--workers", "2").exit_code == 1
    assert invoke("validate", faulty_sample, "--fail-on", "none").exit_code == 0
    assert invoke("validate", faulty_sample, "--select", "S104", "--fail-on", "error").exit_code == 0
    assert invoke("validate", faulty_sample, "--select", "S104", "--fail-on", "warning").exit_code == 1
    r = invoke("validate", faulty_sample, "-o", tmp_path / "v1")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "v1" / "dataset.json").is_file()


def test_report_formats(tmp_path, faulty_sample):
    r = invoke("validate", faulty_sample, "--report-format", "json")
    report = json.loads(r.stdout)
    assert set(report) >= {"democli", "stage", "contract", "episodes", "findings"}
    assert report["episodes"]["checked"] == 60
    assert set(report["findings"][0]) == {"code", "severity", "episode", "key", "frames", "message"}
    r = invoke("validate", faulty_sample, "--report-format", "junit")
    suite = ET.fromstring(r.stdout).find("testsuite")
    assert int(suite.get("failures")) == report["episodes"]["with_errors"]
    r = invoke("validate", faulty_sample, "--report-format", "github")
    lines = r.stdout.splitlines()
    assert all(line.startswith(("::error file=", "::warning file=", "::notice file=")) for line in lines[:-1])
    assert len(lines) - 1 == len(report["findings"])
    target = tmp_path / "report.xml"
    r = invoke("validate", faulty_sample, "--report-format", "junit", "--report-file", target)
    assert r.stdout.startswith("validate: 60 episodes checked")
    ET.parse(target)


def test_bad_option_values(clean_sample):
    r = invoke("validate", clean_sample, "--report-format", "yaml")
    assert r.exit_code == 2
    assert r.output == "Error: --report-format must be one of lines, table, json, junit, github; got 'yaml'\n"
    r = invoke("validate", clean_sample, "--select", "X9")
    assert r.exit_code == 2
    assert r.output.startswith("Error: --select: 'X9' is not a rule code or prefix")
    r = invoke("validate", clean_sample, "--ignore", "V199")
    assert r.output.startswith("Error: --ignore: no rule V199")


def test_rules_lists_every_code_and_docs_are_current():
    from democli.checks import REGISTRY
    from democli.cli.rules import rules_markdown

    r = invoke("rules")
    assert r.exit_code == 0
    assert [line.split()[0] for line in r.output.splitlines()] == sorted(REGISTRY)
    assert (ROOT / "docs" / "rules.md").read_text() == rules_markdown(), (
        "docs/rules.md is stale: run democli rules --format markdown > docs/rules.md"
    )


def test_every_subcommand_has_help():
    for cmd in (["validate"], ["rules"], ["synth"], ["info"], ["contract", "check"]):
        r = invoke(*cmd, "--help")
        assert r.exit_code == 0 and "Usage:" in r.output, cmd
