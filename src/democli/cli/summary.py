"""democli summary"""

from __future__ import annotations

from pathlib import Path
from typing import List

import typer

from democli.cli.app import app


@app.command()
def summary(
    final: Path = typer.Argument(..., help="The last version folder of a run."),
    exports: List[Path] = typer.Argument(None, help="Export folders made from it."),
) -> None:
    """Summarise a whole run: episodes in, dropped per stage with top reasons, splits, exports."""
    from democli.summary import run_summary

    typer.echo(run_summary(final, list(exports or [])))
