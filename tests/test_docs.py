"""Docs that must not drift: the README's command reference, and the CI examples actually work."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys

import yaml

from democli.cli.reference import END, START, reference_markdown

from conftest import ROOT


def test_readme_reference_matches_help():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert START in readme and END in readme
    current = readme[readme.index(START) : readme.index(END) + len(END)]
    assert current == reference_markdown(), "README reference is stale: run python -m democli.cli.reference"


def test_every_command_says_what_it_does():
    from democli.cli.reference import commands

    from typer.testing import CliRunner
    from democli.cli.app import app

    for args in commands():
        out = CliRunner().invoke(app, args + ["--help"]).output
        body = out.split("\n\n")[1].strip()
        assert len(body) > 20, (args, out)


def _democli_steps(path):
    doc = yaml.safe_load(path.read_text())
    steps = doc["jobs"]["validate"]["steps"] if "jobs" in doc else None
    lines = [s["run"] for s in steps if "run" in s] if steps else doc["validate-batch"]["script"]
    return doc.get("env") or doc.get("variables"), [line for line in lines if line.startswith("democli ")]


def _run(line, env, cwd):
    argv = [os.path.expandvars(a) for a in shlex.split(line)]
    full = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    return subprocess.run(
        [sys.executable, "-m", "democli"] + argv[1:], cwd=cwd, env={**full, **env}, capture_output=True, text=True
    )


def test_github_workflow_commands_fail_a_bad_batch_and_pass_a_good_one(tmp_path, faulty_sample, clean_sample):
    variables, lines = _democli_steps(ROOT / "examples/ci/github-actions.yml")
    assert lines
    for sample, expect_failure in ((clean_sample, False), (faulty_sample, True)):
        work = tmp_path / ("bad" if expect_failure else "good")
        (work / "batches").mkdir(parents=True)
        os.symlink(sample, work / "batches" / "new")
        (work / "contracts").mkdir()
        (work / "contracts" / "tabletop-pick-place.yaml").write_text(
            (ROOT / "contracts/tabletop-pick-place.yaml").read_text()
        )
        env = {k: str(v) for k, v in variables.items()}
        os.environ.update(env)
        try:
            results = [_run(line, env, work) for line in lines if "--against" not in line]
        finally:
            for k in env:
                os.environ.pop(k, None)
        codes = [r.returncode for r in results]
        assert all(c in (0, 1) for c in codes), [r.stderr for r in results]
        assert (1 in codes) == expect_failure, codes
        annotations = results[0].stdout
        assert ("::error file=" in annotations) == expect_failure
        assert (work / "democli.xml").is_file()


def test_gitlab_example_is_valid_yaml_with_the_same_commands():
    variables, lines = _democli_steps(ROOT / "examples/ci/gitlab-ci.yml")
    assert set(variables) == {"BATCH", "CONTRACT", "DATASET"}
    assert any("--report-format junit" in line for line in lines)
    assert any("--fail-on error" in line for line in lines)
