"""democli verify"""

from __future__ import annotations

from pathlib import Path

import typer

from democli.cli.app import app


@app.command()
def verify(
    version: Path = typer.Argument(..., help="The version folder to check."),
    json_out: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Re-hash every episode file and sidecar against the manifest; exit 1 when anything differs."""
    import json

    from democli.verify import verify as run_verify

    result = run_verify(version)
    if json_out:
        typer.echo(json.dumps(result.to_dict(), indent=2, sort_keys=True))
    else:
        for kind in ("missing", "changed", "extra"):
            for rel in getattr(result, kind):
                typer.echo(f"{kind:<8} {rel}")
        state = "intact" if result.ok else "DIFFERS from its manifest"
        typer.echo(f"{version}: {result.checked} files checked, {state}")
    if not result.ok:
        raise typer.Exit(1)
