"""split: assign every episode to train / val / test; with -o, write splits.json into a new version."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from democli.formats import Input
from democli.pipeline import RunOptions, run_stage
from democli.stages.split import SplitResult as SplitResult
from democli.stages.split import SplitStage
from democli.stages.split import episode_facts as episode_facts
from democli.stages.split import make_policy as make_policy
from democli.stages.split import parse_ratios as parse_ratios
from democli.stages.split import previous_splits as previous_splits


def same_episodes_plan(inp: Input, keep: set[str] | None = None) -> tuple[list[dict[str, Any]], dict[str, Path]]:
    """The input's manifest entries (those in ``keep``, or all) and their files, linked not copied."""
    episodes, files = [], {}
    for e in inp.version["episodes"]:
        if keep is not None and e["id"] not in keep:
            continue
        episodes.append(e)
        files[e["source"]["path"]] = inp.root / e["source"]["path"]
    return episodes, files


def split(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    seed: int | None = None,
    ratios: str | None = None,
    group_by: str | None = None,
    stratify_by: str | None = None,
    previous: Path | None = None,
    new_contract: bool = False,
    input_format: str = "auto",
    run: RunOptions | None = None,
) -> SplitResult:
    """Assign every episode of input_path to a split (DESIGN §6); with ``out``, write the version."""
    stage = SplitStage(seed=seed, ratios=ratios, group_by=group_by, stratify_by=stratify_by, previous=previous)
    return run_stage(
        stage, input_path, out, contract=contract, new_contract=new_contract, input_format=input_format, run=run
    )
