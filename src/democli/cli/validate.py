"""democli validate"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from democli.cli import common
from democli.cli.app import app


@app.command()
@common.stage_options("validate")
def validate(
    input: Path = typer.Argument(..., help="Raw episode folder, an episode file, or a version folder."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Write the first version folder here."),
    deep: bool = typer.Option(False, "--deep", help="Also decompress every image frame."),
    against: Optional[Path] = typer.Option(
        None,
        "--against",
        help="An existing version: use its contract and report episodes that duplicate one of its episodes.",
    ),
    given=None,  # the input and run options, given by stage_options
    report=None,  # given by stage_options
) -> None:
    """Check every episode against the contract; with -o, write the first version folder."""
    from democli.pipeline.validate import validate as run_validate

    result = run_validate(
        input,
        out=out,
        deep=deep,
        against=against,
        **given,
    )
    common.finish(result, report, f"wrote {result.out} ({result.episodes} episodes)")
