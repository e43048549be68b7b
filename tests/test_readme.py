"""Every README code block line that is a democli command runs as written (exit 0, or 1 for
findings in a report-only run), in a folder laid out as `make dataset` leaves it: build/ with
the chain's version folders, built once per session from a small embedded sample, and ./data
holding raw episodes with their contract. `make` lines are left to the Makefile's own tests."""

from __future__ import annotations

import re
import shlex

import pytest
from typer.testing import CliRunner

from democli.cli.app import app

from conftest import ROOT

CHAIN = [
    ("validate", "00-sample", "01-validate", []),
    ("clean", "01-validate", "02-clean", ["--repair", "quaternions,resample,retime"]),
    ("dedup", "02-clean", "03-dedup", []),
    ("filter", "03-dedup", "04-filter", []),
    ("split", "04-filter", "05-split", []),
    ("normalize", "05-split", "06-normalize", []),
]


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    text = text[: text.index("<!-- reference:start -->")]
    lines = []
    for block in re.findall(r"^```[a-z]*\n(.*?)^```", text, re.S | re.M):
        for line in block.splitlines():
            line = re.sub(r"\s+#\s.*$", "", line).strip()
            words = line.split()
            if words and words[0] in ("democli", ".venv/bin/democli") and not words[1].endswith(":"):
                lines.append(line)
    return lines


@pytest.fixture(scope="session")
def site(tmp_path_factory):
    """A folder as `make dataset` leaves it, from 24 synthetic episodes with realistic faults."""
    from democli.synth import synthesize

    root = tmp_path_factory.mktemp("site")
    synthesize(root / "build" / "00-sample", episodes=24, seed=0, faults="realistic", workers=2)
    runner = CliRunner()
    for stage, src, dst, opts in CHAIN:
        r = runner.invoke(
            app,
            [
                stage,
                str(root / "build" / src),
                "-o",
                str(root / "build" / dst),
                "-j",
                "2",
                *opts,
                "--report-file",
                str(root / "build" / f"{dst}.txt"),
            ],
        )
        assert r.exit_code == 0, (stage, r.output)
    (root / "data").symlink_to(root / "build" / "00-sample")
    return root


def test_readme_has_commands():
    commands = readme_commands()
    assert any(c.split()[1] == "show" for c in commands) and len(commands) >= 5, commands


def test_readme_commands_run_as_written(site, monkeypatch):
    """In README order: a later line may read what an earlier one wrote (my-contract.yaml)."""
    monkeypatch.chdir(site)
    failed = []
    for line in readme_commands():
        argv = shlex.split(line)[1:]
        target = None
        if ">" in argv:
            at = argv.index(">")
            argv, target = argv[:at], argv[at + 1]
        r = CliRunner().invoke(app, argv)
        if r.exit_code not in (0, 1) or not (r.exception is None or isinstance(r.exception, SystemExit)):
            failed.append((line, r.exit_code, r.output))
        elif target is not None:
            (site / target).write_text(r.stdout)
    assert not failed, failed
