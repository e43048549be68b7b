"""normalize: train-only statistics of every normalised feature; with -o, stats.json in a new version."""

from __future__ import annotations

from pathlib import Path

from democli.pipeline import RunOptions, run_stage
from democli.stages.normalize import NormalizeResult as NormalizeResult
from democli.stages.normalize import NormalizeStage


def normalize(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    all_episodes: bool = False,
    new_contract: bool = False,
    input_format: str = "auto",
    run: RunOptions | None = None,
) -> NormalizeResult:
    """Statistics over the train episodes of input_path (DESIGN §6); with ``out``, write the version."""
    stage = NormalizeStage(all_episodes=all_episodes)
    return run_stage(
        stage, input_path, out, contract=contract, new_contract=new_contract, input_format=input_format, run=run
    )
