"""merge: several versions with one contract (or mapped onto it) into one version, ids namespaced."""

from __future__ import annotations

import os
import re
from pathlib import Path

from democli.errors import UsageError
from democli.pipeline import RunOptions, run_stage
from democli.stages.merge import MergeResult as MergeResult
from democli.stages.merge import MergeStage

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,31}$")


def _names(inputs: list[Path], names: str | None) -> list[str]:
    if names is not None:
        out = [n.strip() for n in names.split(",")]
        if len(out) != len(inputs):
            raise UsageError(f"--names gives {len(out)} names for {len(inputs)} inputs", hint="one name per input")
    else:
        out = [re.sub(r"[^A-Za-z0-9_-]", "_", Path(os.path.abspath(p)).name)[:32] or "source" for p in inputs]
    for n in out:
        if not NAME.match(n) or "__" in n:
            raise UsageError(
                f"source name {n!r} cannot prefix episode ids",
                hint="--names a,b: letters, digits, '-' and '_' (no '__'), at most 32",
            )
    if len(set(out)) != len(out):
        raise UsageError(
            f"two inputs have the name {sorted(n for n in out if out.count(n) > 1)[0]!r}",
            hint="name them with --names a,b",
        )
    return out


def _maps(maps: list[str], names: list[str]) -> dict[str, Path]:
    """--map NAME=FILE, or FILE whose stem is a source's name (B.yaml maps source B)."""
    out: dict[str, Path] = {}
    for given in maps:
        name, _, file = given.partition("=") if "=" in given else (Path(given).stem, "", given)
        if name not in names:
            raise UsageError(
                f"--map {given}: no input is named {name!r} (inputs: {', '.join(names)})",
                hint="give --map NAME=FILE with NAME one of the inputs' names",
            )
        if name == names[0]:
            raise UsageError(
                f"--map {given}: {name} is the first input, whose names the merge keeps",
                hint="map the other inputs onto the first",
            )
        out[name] = Path(file)
    return out


def merge(
    inputs: list[Path],
    *,
    out: Path | None = None,
    names: str | None = None,
    maps: tuple[str, ...] = (),
    drop_duplicates: bool = False,
    name: str | None = None,
    run: RunOptions | None = None,
) -> MergeResult:
    """Merge version folders into one: the first's contract, every other's equal to it (after its
    --map), ids ``<source>__<id>``, exact duplicates across sources Q304 (dropped when asked)."""
    run = run or RunOptions()
    if len(inputs) < 2:
        raise UsageError("merge needs at least two versions", hint="democli merge A B -o OUT")
    labels = _names(list(inputs), names)
    mapping_files = _maps(list(maps), labels)
    stage = MergeStage(labels, mapping_files, drop_duplicates=drop_duplicates, name=name)
    return run_stage(stage, Path(inputs[0]), out, run=run, more_inputs=[Path(p) for p in inputs[1:]])
