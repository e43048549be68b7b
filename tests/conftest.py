"""Shared fixtures: an isolated cache, synthetic datasets with known truth, the real samples."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from hypothesis import settings

ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = ROOT.parent / "shared" / "data"
CONTRACT = ROOT / "contracts" / "tabletop-pick-place.yaml"

# The property tests draw the same examples on every run of the suite, so a run passes or fails
# on the code alone; DEMOCLI_FUZZ_SECONDS (`make fuzz`) lets them draw new ones, as it lets the
# atheris harnesses search (tests/test_fuzz.py).
settings.register_profile("suite", derandomize=True)
settings.register_profile("search", derandomize=False)
settings.load_profile("search" if os.environ.get("DEMOCLI_FUZZ_SECONDS") else "suite")


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("DEMOCLI_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))


def shared_data(relpath: str = "") -> Path:
    """A real sample under ../shared/data: skipped when absent, a failure when absent in CI."""
    path = SHARED_DATA / relpath
    if not path.exists():
        if os.environ.get("CI") == "true":
            pytest.fail(f"{path} is missing in CI; the real samples must sit beside the clone")
        pytest.skip(f"{path} is not here (the real samples sit beside the clone as ../shared/data)")
    return path


@pytest.fixture(scope="session")
def clean_sample(tmp_path_factory) -> Path:
    """50 clean synthetic episodes (read-only for tests: copy before writing)."""
    from democli.synth import synthesize

    out = tmp_path_factory.mktemp("clean") / "raw"
    synthesize(out, episodes=50, seed=7, faults="none", workers=2)
    return out


@pytest.fixture(scope="session")
def faulty_sample(tmp_path_factory) -> Path:
    """Every fault kind injected at least once, with faults.json as ground truth."""
    from democli.synth import synthesize

    out = tmp_path_factory.mktemp("faulty") / "raw"
    synthesize(out, episodes=60, seed=11, faults="all", workers=2)
    return out


def ground_truth(folder: Path) -> list[dict]:
    return json.loads((folder / "faults.json").read_text())["faults"]


def copy_tree(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file's bytes below folder, to prove an input was not touched."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}
