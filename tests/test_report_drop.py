"""The report's worst-episodes table prints the command that drops those episodes; run as printed (by a
shell, with democli on PATH), it writes a version without exactly those episodes."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from democli.pipeline import RunOptions

RUN = RunOptions(workers=0, cache_dir=None)


@pytest.fixture(scope="module")
def v1(tmp_path_factory) -> Path:
    from democli.pipeline.validate import validate
    from democli.synth import synthesize

    base = tmp_path_factory.mktemp("drop")
    synthesize(base / "raw", episodes=14, seed=3, faults="nan=0.2,saturation=0.2", workers=1)
    validate(base / "raw", out=base / "v1", run=RUN)
    return base / "v1"


def _ids(version: Path) -> set[str]:
    return {e["id"] for e in json.loads((version / "dataset.json").read_text())["episodes"]}


def test_the_printed_command_drops_exactly_the_worst_episodes(v1, tmp_path):
    import html

    from typer.testing import CliRunner

    from democli.cli.app import app
    from democli.pipeline.report import report

    pytest.importorskip("matplotlib")
    page = tmp_path / "report.html"
    doc = report(v1, out=page, run=RUN).document
    worst = [w["episode"] for w in doc["findings"]["worst"]]
    assert worst, "the sample's faults must leave flagged episodes in v1"
    command = doc["findings"]["drop_command"]
    assert html.escape(command) in page.read_text(encoding="utf-8")
    table = CliRunner().invoke(app, ["report", str(v1)])
    assert table.exit_code == 0 and command in table.output

    shim = tmp_path / "bin" / "democli"  # democli as a user has it on PATH
    shim.parent.mkdir()
    shim.write_text(f'#!/bin/sh\nexec {sys.executable} -m democli "$@"\n')
    shim.chmod(shim.stat().st_mode | stat.S_IXUSR)
    env = {**os.environ, "PATH": f"{shim.parent}{os.pathsep}{os.environ['PATH']}"}
    env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
    work = tmp_path / "shell"
    work.mkdir()
    done = subprocess.run(["sh", "-c", command], cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    pruned = v1.parent / f"{v1.name}-pruned"
    assert _ids(pruned) == _ids(v1) - set(worst)
    removed = json.loads((pruned / "removed.json").read_text())["removed"]
    assert sorted(r["episode"] for r in removed) == sorted(worst)


def test_no_worst_episodes_no_command():
    from democli.pipeline.report import drop_command

    assert drop_command(Path("v"), []) is None
    assert drop_command(Path("build/06 x"), ["a", "b"]) == (
        "printf '%s\\n' a b > worst-episodes.txt && democli filter 'build/06 x' -o 'build/06 x-pruned' "
        "--drop-ids worst-episodes.txt"
    )
