"""democli log, democli diff"""

from __future__ import annotations

from pathlib import Path

import typer

from democli.cli.app import app


@app.command()
def log(version: Path = typer.Argument(..., help="A version folder.")) -> None:
    """Print the chain of versions back to the raw input, from the manifests alone."""
    # exit 1 when a parent is missing or changed since its child was made
    from democli.lineage import format_lineage, lineage

    steps = lineage(version)
    typer.echo(format_lineage(steps))
    if any(step.parent_ok is False for step in steps):
        raise typer.Exit(1)


@app.command("diff")
def diff_cmd(
    a: Path = typer.Argument(..., help="The older version."),
    b: Path = typer.Argument(..., help="The newer version."),
    json_out: bool = typer.Option(False, "--json", help="Print the diff as JSON."),
) -> None:
    """List episodes added, removed (with the stage and reason) and changed between two versions."""
    import json

    from democli.lineage import diff

    d = diff(a, b)
    if json_out:
        typer.echo(json.dumps(d, indent=2, sort_keys=True))
        return
    for eid in d["added"]:
        typer.echo(f"added    {eid}")
    for r in d["removed"]:
        why = (
            f" by {r['stage']} ({r['reason']}{': ' + ','.join(r['codes']) if r.get('codes') else ''})"
            if r["stage"]
            else ""
        )
        typer.echo(f"removed  {r['episode']}{why}")
    for eid in d["changed"]:
        typer.echo(f"changed  {eid}")
    typer.echo(
        f"{len(d['added'])} added, {len(d['removed'])} removed, {len(d['changed'])} changed, {d['unchanged']} unchanged"
    )
