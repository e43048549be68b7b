"""append: add a validated batch of new episodes to an existing version (``stages/append.py``)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from democli.pipeline import RunOptions, Setup, check_output, run_stage
from democli.pipeline.validate import validate
from democli.stages.append import AppendResult as AppendResult
from democli.stages.append import AppendStage


def append(
    version: Path,
    batch: Path,
    *,
    out: Path,
    id_prefix: str = "",
    contract: Path | None = None,
    new_contract: bool = False,
    run: RunOptions | None = None,
) -> AppendResult:
    run = run or RunOptions()
    check_output(batch, out)

    def check(setup: Setup) -> Any:
        return validate(
            Path(batch),
            contract=Path(setup.resolved.source) if contract is None else contract,
            new_contract=True,
            hashes=True,
            follow_symlinks=run.follow_symlinks,
            run=run,
        )

    stage = AppendStage(batch, check, id_prefix, run.follow_symlinks)
    # The version's own files are never followed out of it; the batch's, as asked.
    return run_stage(
        stage, version, out, contract=contract, new_contract=new_contract, run=replace(run, follow_symlinks=False)
    )
