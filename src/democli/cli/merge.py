"""democli merge"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from democli.cli import common
from democli.cli.app import app


@app.command()
@common.stage_options("merge", input_format=False)
def merge(
    inputs: List[Path] = typer.Argument(..., help="Two or more version folders; the first's contract and names rule."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Write the merged version folder here."),
    names: Optional[str] = typer.Option(
        None, "--names", help="Comma-separated source names that prefix the episode ids (default: each folder's name)."
    ),
    map_: Optional[List[str]] = typer.Option(
        None,
        "--map",
        metavar="NAME=FILE",
        help="NAME=FILE (or FILE named after a source, e.g. "
        "b.yaml): that source's keys and cameras renamed (docs/merge.md).",
    ),
    drop_duplicates: bool = typer.Option(
        False,
        "--drop-duplicates",
        help="Drop a later source's exact duplicates of an earlier source's episodes (Q304).",
    ),
    name: Optional[str] = typer.Option(None, "--name", help="The merged dataset's name (default: the first's)."),
    given=None,  # the input and run options, given by stage_options
    report=None,  # given by stage_options
) -> None:
    """Merge versions with one contract (or --map onto it) into one version, ids namespaced by source."""
    from democli.errors import UsageError
    from democli.pipeline.merge import merge as run_merge

    if given.pop("contract") is not None or given.pop("new_contract"):
        raise UsageError(
            "merge uses its inputs' own contracts; --contract and --new-contract do not apply",
            hint="rename keys and cameras with --map NAME=FILE",
        )
    result = run_merge(
        list(inputs), out=out, names=names, maps=tuple(map_ or ()), drop_duplicates=drop_duplicates, name=name, **given
    )
    m = result.report["merge"]
    typer.echo(
        f"merge: {m['episodes']} episodes from {len(m['sources'])} sources, {m['duplicates']} exact "
        f"duplicates across sources ({m['dropped']} dropped)",
        err=True,
    )
    common.finish(result, report, f"wrote {result.out} ({result.episodes} episodes)")
