"""democli synth"""

from __future__ import annotations

from pathlib import Path

import typer

from democli.cli.app import app


@app.command()
def synth(
    out: Path = typer.Argument(..., help="Folder to create with the synthetic episodes."),
    episodes: int = typer.Option(50, "--episodes", "-n", help="How many episodes."),
    seed: int = typer.Option(0, "--seed", help="Same seed, same bytes."),
    faults: str = typer.Option(
        "none", "--faults", help="none | all | realistic | kind=rate,... (--list-faults shows the kinds)."
    ),
    workers: int = typer.Option(1, "--workers", "-j", help="Worker processes."),
    list_faults: bool = typer.Option(False, "--list-faults", help="List the fault kinds and their rule codes."),
) -> None:
    """Write realistic pick-and-place episodes in the canonical layout, with opt-in injected faults
    and a ground-truth faults.json naming each one."""
    from democli.synth import FAULT_KINDS, synthesize

    if list_faults:
        for kind, code in FAULT_KINDS.items():
            typer.echo(f"{kind:<22} {code}")
        return
    result = synthesize(out, episodes=episodes, seed=seed, faults=faults, workers=workers)
    typer.echo(f"wrote {result.episodes} episodes to {result.path} ({len(result.faults)} injected faults)")
