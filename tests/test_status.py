"""democli status: up to date or stale and why, after each kind of change, from the manifests alone."""

from __future__ import annotations

import os

import pytest
from typer.testing import CliRunner

from democli.cli.app import app

from conftest import CONTRACT

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    from democli.synth import synthesize

    out = tmp_path_factory.mktemp("status") / "raw"
    synthesize(out, episodes=6, seed=3, faults="none", workers=1)
    return out


@pytest.fixture
def build(raw, tmp_path, monkeypatch):
    """build/01-validate -> build/02-clean, with make's stamps older than both; paths relative to cwd."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "build" / ".stamps").mkdir(parents=True)
    for name in ("01-validate", "02-clean"):
        stamp = tmp_path / "build" / ".stamps" / name
        stamp.write_text("democli=0.1.0\n")
        os.utime(stamp, (1, 1))
    assert invoke("validate", raw, "-o", "build/01-validate", "-j", "0", "--report-file", "v.txt").exit_code == 0
    assert (
        invoke("clean", "build/01-validate", "-o", "build/02-clean", "-j", "0", "--report-file", "c.txt").exit_code == 0
    )
    return tmp_path / "build"


UP = "build/01-validate  validate   up to date\n"


def test_up_to_date(build):
    r = invoke("status", "build")
    assert r.exit_code == 0
    assert r.output == UP + "build/02-clean     clean      up to date\nall 2 versions up to date\n"


def test_options_changed(build):
    stamp = build / ".stamps" / "02-clean"
    stamp.write_text("--drop-on warning democli=0.1.0\n")
    later = (build / "02-clean" / "dataset.json").stat().st_mtime + 5
    os.utime(stamp, (later, later))
    assert invoke("status", "build").output == (
        UP + "build/02-clean     clean      stale\n"
        "    options changed: make would run it with [--drop-on warning democli=0.1.0] (.stamps/02-clean)\n"
        "1 of 2 versions stale; make dataset would redo them, from build/02-clean\n"
    )


def test_input_changed(build, raw):
    assert (
        invoke(
            "validate", raw, "-o", "build/01-validate", "-j", "0", "--force", "--select", "V", "--report-file", "v.txt"
        ).exit_code
        == 0
    )
    assert invoke("status", "build").output == (
        UP + "build/02-clean     clean      stale\n"
        "    input changed: build/01-validate was rewritten after this version was made\n"
        "1 of 2 versions stale; make dataset would redo them, from build/02-clean\n"
    )


def test_contract_changed(build, raw, tmp_path):
    changed = tmp_path / "c2.yaml"
    changed.write_text(CONTRACT.read_text().replace("version: 1.0.0", "version: 1.1.0"))
    from democli.contract import load_contract

    old, new = load_contract(CONTRACT).sha256[:12], load_contract(changed).sha256[:12]
    assert (
        invoke(
            "validate",
            raw,
            "-o",
            "build/01-validate",
            "-j",
            "0",
            "--force",
            "--contract",
            changed,
            "--report-file",
            "v.txt",
        ).exit_code
        == 0
    )
    assert invoke("status", "build").output == (
        UP + "build/02-clean     clean      stale\n"
        "    input changed: build/01-validate was rewritten after this version was made\n"
        f"    contract changed: build/01-validate has tabletop-pick-place 1.1.0 ({new}), this version "
        f"tabletop-pick-place 1.0.0 ({old})\n"
        "1 of 2 versions stale; make dataset would redo them, from build/02-clean\n"
    )


def test_democli_version_changed(build, monkeypatch):
    import democli.status

    monkeypatch.setattr(democli.status, "__version__", "9.9.9")
    out = invoke("status", "build").output
    assert out == (
        "build/01-validate  validate   stale\n"
        "    democli version changed: made by democli 0.1.0, this is 9.9.9\n"
        "build/02-clean     clean      stale\n"
        "    input stale: build/01-validate will be redone first\n"
        "    democli version changed: made by democli 0.1.0, this is 9.9.9\n"
        "2 of 2 versions stale; make dataset would redo them, from build/01-validate\n"
    )


def test_a_stale_input_makes_its_children_stale(build):
    stamp = build / ".stamps" / "01-validate"
    later = (build / "02-clean" / "dataset.json").stat().st_mtime + 5
    os.utime(stamp, (later, later))
    out = invoke("status", "build").output
    assert "build/02-clean     clean      stale\n    input stale: build/01-validate will be redone first\n" in out


def test_missing_build(tmp_path):
    r = invoke("status", tmp_path / "nope")
    assert r.exit_code == 2
    assert r.output == (
        f"Error: {tmp_path / 'nope'}: no such build folder\n  make dataset writes one; democli status BUILD\n"
    )
