"""democli status"""

from __future__ import annotations

from pathlib import Path

import typer

from democli.cli.app import app


@app.command()
def status(build: Path = typer.Argument(Path("build"), help="A build folder of version folders (make's OUT).")) -> None:
    """Say, for each version folder of a build, up to date or stale and why (input, options,
    contract or democli version changed), from the manifests and make's stamps alone."""
    from democli.status import format_status, status as build_status

    typer.echo(format_status(build_status(build)), nl=False)
