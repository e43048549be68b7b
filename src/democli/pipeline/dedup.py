"""dedup: exact and near duplicate episodes, within IN and against another dataset."""

from __future__ import annotations

from pathlib import Path

from democli.pipeline import RunOptions, run_stage
from democli.stages.dedup import KEEP as KEEP
from democli.stages.dedup import NEAR_THRESHOLD
from democli.stages.dedup import DedupResult as DedupResult
from democli.stages.dedup import DedupStage


def dedup(
    input_path: Path,
    *,
    out: Path | None = None,
    against: Path | None = None,
    exact_resolution: float = 0.01,
    near_threshold: float = NEAR_THRESHOLD,
    keep: str = "first",
    contract: Path | None = None,
    input_format: str = "auto",
    new_contract: bool = False,
    run: RunOptions | None = None,
) -> DedupResult:
    """Find exact and near duplicates in IN (and against ``against``); with ``out``, drop them."""
    stage = DedupStage(against, exact_resolution, near_threshold, keep)
    return run_stage(
        stage, input_path, out, contract=contract, new_contract=new_contract, input_format=input_format, run=run
    )
