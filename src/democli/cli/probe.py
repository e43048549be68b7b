"""democli probe"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from democli.cli import common
from democli.cli.app import app


@app.command()
@common.stage_options("probe", cache=False)
def probe(
    input: Path = typer.Argument(..., help="A version folder with splits.json (and stats.json)."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Write a new version (with reports/probe.json) here."),
    epochs: int = typer.Option(50, "--epochs", help="Training epochs of the policy."),
    seed: int = typer.Option(0, "--seed", help="Seed of the weights and the minibatch order."),
    backend: str = typer.Option(
        "auto", "--backend", metavar="auto|numpy|torch", help="auto (torch if importable, else numpy), numpy or torch."
    ),
    max_frames: int = typer.Option(
        200_000,
        "--max-frames",
        help="Train + val frames read at most; beyond it, evenly spaced episodes of each split.",
    ),
    lag_tolerance: int = typer.Option(
        0, "--lag-tolerance", help="A best action shift within this many frames of 0 is not reported (T112)."
    ),
    given=None,  # the input and run options, given by stage_options
    report=None,  # given by stage_options
) -> None:
    """Train a small behaviour-cloning policy on the train split and evaluate it on val: loss curves,
    a verdict against the mean action, per-dimension R², and action lag, normalisation and per-group checks."""
    from democli.pipeline.probe import probe as run_probe

    result = run_probe(
        input,
        out=out,
        epochs=epochs,
        seed=seed,
        backend=backend,
        max_frames=max_frames,
        lag_tolerance=lag_tolerance,
        **given,
    )
    p = result.probe
    typer.echo(
        f"probe: {p['verdict']} after {len(p['val_loss'])} epochs, val loss {p['val_loss'][-1]} "
        f"(mean action {p['baseline_val_loss']}), best action shift {p['alignment']['best_shift']:+d}",
        err=True,
    )
    common.finish(result, report, f"wrote {result.out}")
