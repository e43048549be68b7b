"""clean: drop episodes whose findings reach --drop-on, apply the opt-in repairs, write OUT."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from democli.errors import UsageError
from democli.pipeline import RunOptions, run_stage
from democli.stages.clean import DROP_ON as DROP_ON
from democli.stages.clean import REPAIRS
from democli.stages.clean import CleanResult as CleanResult
from democli.stages.clean import CleanStage


def parse_repairs(text: str | None) -> tuple[str, ...]:
    if not text:
        return ()
    out: list[str] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if part not in REPAIRS:
            raise UsageError(f"--repair: unknown repair {part!r}; choose from {', '.join(REPAIRS)}")
        out.append(part)
    return tuple(sorted(set(out)))


def clean(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    drop_on: str = "error",
    repairs: tuple[str, ...] = (),
    input_format: str = "auto",
    new_contract: bool = False,
    max_bridge_s: float | None = None,
    run: RunOptions | None = None,
) -> CleanResult:
    """Drop episodes with findings at or above ``drop_on``; repair the rest as asked."""
    from democli.pipeline.validate import validate

    run = run or RunOptions()

    def recheck() -> dict[str, Any]:
        # validate reports a raw folder's links that lead outside it (F108), as clean must.
        return validate(
            Path(input_path),
            contract=contract,
            input_format=input_format,
            follow_symlinks=run.follow_symlinks,
            new_contract=new_contract,
            run=run,
        ).report

    stage = CleanStage(recheck, drop_on, repairs, max_bridge_s)
    return run_stage(
        stage, input_path, out, contract=contract, new_contract=new_contract, input_format=input_format, run=run
    )
