"""democli split"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from democli.cli import common
from democli.cli.app import app


@app.command()
@common.stage_options("split")
def split(
    input: Path = typer.Argument(..., help="A version folder (or, without -o, any readable input)."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Write the new version here."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Shuffle seed (default: the contract's split.seed)."),
    ratios: Optional[str] = typer.Option(
        None, "--ratios", help="train=0.8,val=0.1,test=0.1 (default: the contract's)."
    ),
    group_by: Optional[str] = typer.Option(
        None, "--group-by", help="Metadata field whose groups never straddle splits; '' for none."
    ),
    stratify_by: Optional[str] = typer.Option(None, "--stratify-by", help="Comma-separated metadata fields."),
    previous: Optional[Path] = typer.Option(
        None, "--previous", help="Keep the assignments of this version or splits.json (default: IN's lineage)."
    ),
    given=None,  # the input and run options, given by stage_options
    report=None,  # given by stage_options
) -> None:
    """Assign episodes to train / val / test by group, stratified, sticky on growth; writes splits.json."""
    from democli.pipeline.split import split as run_split

    result = run_split(
        input,
        out=out,
        seed=seed,
        ratios=ratios,
        group_by=group_by,
        stratify_by=stratify_by,
        previous=previous,
        **given,
    )
    c = result.splits["counts"]
    typer.echo(f"split: train {c['train']}, val {c['val']}, test {c['test']}", err=True)
    largest = result.report["split"]["action_distance"]["largest"]
    if largest:
        typer.echo(
            f"largest action distance to train: {largest['key']} dimension {largest['dimension']} "
            f"({largest['split']}) {largest['distance']:.4g}",
            err=True,
        )
    common.finish(result, report, f"wrote {result.out}")
