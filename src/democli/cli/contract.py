"""democli contract check"""

from __future__ import annotations

from pathlib import Path

import typer

from democli.cli import common
from democli.cli.app import contract_app


@contract_app.command("check")
def check(file: Path = typer.Argument(..., help="The contract YAML to check.")) -> None:
    """Print the contract back normalised (defaults applied) with its sha256, or the error."""
    from democli.contract import load_contract

    c = load_contract(file)
    typer.echo(c.dump_yaml(), nl=False)
    typer.echo(f"# sha256: {c.sha256}")


@contract_app.command("infer")
def infer(
    input: Path = typer.Argument(
        ..., help="An episode folder or file, a LeRobot, RLDS or replay-buffer folder, a version."
    ),
    input_format: str = common.INPUT_FORMAT,
    sample: int = typer.Option(100, "--sample", help="Episodes to look at, spread over the input."),
    name: str = typer.Option(None, "--name", help="The contract's name (default: the input's folder name)."),
) -> None:
    """Print a draft contract inferred from a sample of episodes; lines marked CONFIRM need a person."""
    from democli.infer import infer_contract

    result = infer_contract(input, input_format, sample, name)
    typer.echo(result.text, nl=False)
    typer.echo(f"inferred from {result.episodes_sampled} episodes ({result.input_format})", err=True)
