"""democli append"""

from __future__ import annotations

from pathlib import Path

import typer

from democli.cli import common
from democli.cli.app import app


@app.command()
@common.stage_options("append", input_format=False)
def append(
    version: Path = typer.Argument(..., help="The version the batch joins."),
    batch: Path = typer.Argument(..., help="A folder of new episode files."),
    out: Path = typer.Option(..., "-o", "--out", help="The new version folder."),
    id_prefix: str = typer.Option("", "--id-prefix", help="Put before every new episode id (keeps ids unique)."),
    given=None,  # the input and run options, given by stage_options
    report=None,  # given by stage_options
) -> None:
    """Add a batch of new episodes to a version, validating only the new ones; a later split keeps
    every existing assignment and assigns only the new groups."""
    from democli.pipeline.append import append as run_append

    result = run_append(version, batch, out=out, id_prefix=id_prefix, **given)
    common.finish(result, report, f"wrote {result.out} ({len(result.added)} episodes added)")
