"""Fast start: the CLI shell and the rule registry load without numpy or any reader.

`democli --help` and `democli rules` must stay well under 0.3 s; numpy alone costs about a
third of that. The wall time is not asserted (it depends on the machine); what is imported
is, and that is what decides the time.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parent.parent / "src"
HEAVY = ("numpy", "h5py", "pyarrow", "yaml", "xxhash", "ray", "PIL", "av", "matplotlib")


def imported(statement: str) -> set[str]:
    """Top-level package names a fresh interpreter imports to run statement (-X importtime)."""
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", statement], capture_output=True, text=True, env=env, timeout=60
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    names = set()
    for line in proc.stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            names.add(line.rsplit("|", 1)[1].strip().split(".")[0])
    assert "democli" in names  # the parse itself works: an empty set would pass everything
    return names


@pytest.mark.parametrize(
    "statement",
    [
        "import democli.cli.app",
        "import democli.checks",
        "from democli.cli.rules import rules_markdown; rules_markdown()",
    ],
)
def test_no_heavy_imports(statement):
    heavy = sorted(imported(statement) & set(HEAVY))
    assert heavy == [], f"{statement!r} imports {heavy}: import them inside the functions that need them"


def test_registry_complete_without_numpy():
    """The lazily importing rule modules still register every rule (the count docs/rules.md lists)."""
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    code = "import sys; from democli.checks import REGISTRY; print(len(REGISTRY), 'numpy' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60
    ).stdout.split()
    documented = (Path(__file__).resolve().parent.parent / "docs" / "rules.md").read_text().count("\n## ")
    assert out == [str(documented), "False"]
