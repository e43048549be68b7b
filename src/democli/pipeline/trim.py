"""trim: cut idle stretches at each episode's ends (and, asked, inside it); with -o, write OUT."""

from __future__ import annotations

from pathlib import Path

from democli.pipeline import RunOptions, run_stage
from democli.stages.trim import DEFAULT_KEEP_PAUSE_S as DEFAULT_KEEP_PAUSE_S
from democli.stages.trim import TrimResult as TrimResult
from democli.stages.trim import TrimStage


def trim(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    inside: bool = False,
    keep_pause_s: float | None = None,
    new_contract: bool = False,
    input_format: str = "auto",
    run: RunOptions | None = None,
) -> TrimResult:
    """Cut the idle head and tail of every episode (``inside``: also shorten inner idle stretches to
    ``keep_pause_s``); every stream cut alike, each cut in the report and trim.json."""
    stage = TrimStage(inside, keep_pause_s)
    return run_stage(
        stage, input_path, out, contract=contract, new_contract=new_contract, input_format=input_format, run=run
    )
