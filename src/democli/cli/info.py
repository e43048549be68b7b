"""democli info"""

from __future__ import annotations

from pathlib import Path

import typer

from democli.cli.app import app


@app.command()
def info(version: Path = typer.Argument(..., help="A version folder (it holds dataset.json).")) -> None:
    """Summarise a version folder from its manifest and reports: episodes, findings by rule."""
    from democli.summary import format_summary, summarize

    typer.echo(format_summary(summarize(version)))
