"""democli dedup"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from democli.cli import common
from democli.cli.app import app


@app.command()
@common.stage_options("dedup")
def dedup(
    input: Path = typer.Argument(..., help="A version folder (with -o), or any readable input (report only)."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Write the deduplicated version folder here."),
    against: Optional[Path] = typer.Option(
        None, "--against", help="Also compare with this dataset; its episodes are never removed."
    ),
    exact_resolution: float = typer.Option(
        0.01, "--exact-resolution", help="Actions are rounded to this step before hashing."
    ),
    near_threshold: float = typer.Option(
        0.01, "--near-threshold", help="DTW distance under which two episodes are near duplicates."
    ),
    keep: str = typer.Option(
        "first", "--keep", metavar="first|best", help="Which copy stays: first (by episode id) | best."
    ),
    given=None,  # the input and run options, given by stage_options
    report=None,  # given by stage_options
) -> None:
    """Find exact and near duplicate episodes; with -o, write a version without them."""
    from democli.pipeline.dedup import dedup as run_dedup

    common.check_choice(keep, ("first", "best"), "--keep")
    result = run_dedup(
        input,
        out=out,
        against=against,
        exact_resolution=exact_resolution,
        near_threshold=near_threshold,
        keep=keep,
        **given,
    )
    common.finish(result, report, f"wrote {result.out} ({result.episodes} episodes, {len(result.removed)} removed)")
