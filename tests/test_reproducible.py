"""The whole chain is reproducible: every sidecar byte-identical across runs and worker counts,
and `make dataset` from a fresh clone runs once and then has nothing to do."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from democli.pipeline import RunOptions
from democli.pipeline.clean import clean
from democli.pipeline.dedup import dedup
from democli.pipeline.filter import filter_episodes
from democli.pipeline.normalize import normalize
from democli.pipeline.split import split
from democli.pipeline.validate import validate

from conftest import ROOT

STAGES = ("01-validate", "02-clean", "03-dedup", "04-filter", "05-split", "06-normalize")


def run_chain(raw: Path, out: Path, workers: int) -> None:
    run = RunOptions(workers=workers, cache_dir=None)
    validate(raw, out=out / STAGES[0], run=run)
    clean(out / STAGES[0], out=out / STAGES[1], repairs=("quaternions",), run=run)
    dedup(out / STAGES[1], out=out / STAGES[2], run=run)
    filter_episodes(out / STAGES[2], out=out / STAGES[3], run=run)
    split(out / STAGES[3], out=out / STAGES[4], run=run)
    normalize(out / STAGES[4], out=out / STAGES[5], run=run)


def sidecars(out: Path) -> dict[str, bytes]:
    files = {}
    for stage in STAGES:
        for path in sorted((out / stage).rglob("*")):
            if path.is_file() and "episodes" not in path.relative_to(out / stage).parts[:1]:
                files[f"{stage}/{path.relative_to(out / stage).as_posix()}"] = path.read_bytes()
    return files


def test_chain_is_byte_identical_across_runs_and_worker_counts(tmp_path, faulty_sample):
    run_chain(faulty_sample, tmp_path / "a", workers=2)
    run_chain(faulty_sample, tmp_path / "b", workers=1)
    a, b = sidecars(tmp_path / "a"), sidecars(tmp_path / "b")
    assert sorted(a) == sorted(b)
    for name in ("dataset.json", "splits.json", "stats.json", "quality.json", "removed.json"):
        assert any(k.endswith(name) for k in a), f"the chain wrote no {name}"
    different = [k for k in a if a[k] != b[k]]
    assert different == []
    for name, data in a.items():
        if name.endswith((".json", ".yaml")):
            assert str(tmp_path).encode() not in data and str(faulty_sample).encode() not in data, name


@pytest.mark.slow
def test_make_dataset_from_a_fresh_clone_then_nothing_to_do(tmp_path):
    if not (ROOT / ".git").exists() or shutil.which("git") is None or shutil.which("make") is None:
        pytest.skip("needs git and make and a git checkout")
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    args = ["make", "dataset", "EPISODES=30", "FORMATS="]
    first = subprocess.run(args, cwd=clone, env=env, capture_output=True, text=True)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    assert "democli run: 30 episodes in" in first.stdout
    second = subprocess.run(args, cwd=clone, env=env, capture_output=True, text=True)
    assert second.returncode == 0
    # make prints democli status first (every version up to date), and no stage runs again
    assert "all 6 versions up to date" in second.stdout, second.stdout
    assert ".venv/bin/democli" not in second.stdout, second.stdout


def test_make_reruns_validate_when_data_changes_even_if_older_than_the_build(tmp_path):
    """DATA's path and listing are part of validate's stamp: a folder replaced by an older one, or a
    file rewritten with an old mtime, re-runs validate; `make -n` reports it without touching stamps."""
    import json
    import sys

    venv = Path(sys.prefix)
    if shutil.which("make") is None or not (venv / ".installed").is_file():
        pytest.skip("needs make and the venv that `make test` installs")
    democli = str(venv / "bin" / "democli")
    out, data = tmp_path / "build", tmp_path / "data"

    def synth(n: int) -> None:
        shutil.rmtree(data, ignore_errors=True)
        subprocess.run(
            [democli, "synth", str(data), "--episodes", str(n), "--seed", "1", "--faults", "none", "--workers", "1"],
            check=True,
            capture_output=True,
        )
        for path in [*data.rglob("*"), data]:
            os.utime(path, (1_500_000_000, 1_500_000_000))  # older than any build

    def make(*flags: str) -> subprocess.CompletedProcess:
        args = ["make", *flags, f"VENV={venv}", f"OUT={out}", f"DATA={data}", "WORKERS=0", f"{out}/01-validate"]
        return subprocess.run(args, cwd=ROOT, capture_output=True, text=True)

    def episodes() -> int:
        return len(json.loads((out / "01-validate" / "dataset.json").read_text())["episodes"])

    synth(4)
    assert make().returncode == 0 and episodes() == 4
    assert "is up to date" in make().stdout
    synth(6)  # another batch in the same place, every file older than build/01-validate
    stamp = out / ".stamps" / "01-validate"
    before = (stamp.read_bytes(), stamp.stat().st_mtime_ns)
    dry = make("-n")
    assert dry.returncode == 0 and "democli validate" in dry.stdout
    assert (stamp.read_bytes(), stamp.stat().st_mtime_ns) == before and episodes() == 4
    assert make().returncode == 0 and episodes() == 6
