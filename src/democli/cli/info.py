"""democli info"""

from __future__ import annotations

from pathlib import Path

import typer

from democli.cli.app import app


@app.command()
def info(
    version: Path = typer.Argument(..., help="A version folder (it holds dataset.json)."),
    plain: bool = typer.Option(False, "--plain", help="Plain text lines instead of tables."),
    episodes: bool = typer.Option(
        False, "--episodes", help="List every episode: id, frames, duration, task, operator, success, split."
    ),
) -> None:
    """Summarise a version folder from its manifest, reports and sidecars: episodes, findings by rule,
    splits, statistics; `democli report` draws the figures."""
    from democli.summary import format_summary, render_summary, summarize

    if episodes:
        from democli.cli.show import _require_version
        from democli.summary import episode_rows, format_rows

        _require_version(version)
        typer.echo(format_rows(episode_rows(version)), nl=False)
        return
    s = summarize(version)
    if plain:
        typer.echo(format_summary(s))
        return
    from rich.console import Console

    render_summary(s, Console(soft_wrap=False))
