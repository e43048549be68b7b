"""democli contract check"""

from __future__ import annotations

from pathlib import Path

import typer

from democli.cli.app import contract_app


@contract_app.command("check")
def check(file: Path = typer.Argument(..., help="The contract YAML to check.")) -> None:
    """Print the contract back normalised (defaults applied) with its sha256, or the error."""
    from democli.contract import load_contract

    c = load_contract(file)
    typer.echo(c.dump_yaml(), nl=False)
    typer.echo(f"# sha256: {c.sha256}")
