"""democli filter"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from democli.cli import common
from democli.cli.app import app


@app.command("filter")
@common.stage_options("filter")
def filter_command(
    input: Path = typer.Argument(..., help="A version folder (or, without -o, any readable input)."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Write the filtered version here."),
    drop_bottom: Optional[float] = typer.Option(
        None,
        "--drop-bottom",
        help="Share of each task variant's ranked "
        "episodes to drop by composite score (default 0.10 where the score "
        "rests on two or more signals, else 0).",
    ),
    weights: Optional[str] = typer.Option(
        None, "--weights", help="success=…,smoothness=…,efficiency=…,duration=…,pauses=… (others keep defaults)."
    ),
    keep_failures: bool = typer.Option(False, "--keep-failures", help="Keep every failed episode, labelled."),
    keep_ids: Optional[Path] = typer.Option(
        None,
        "--keep-ids",
        help="Keep only the episodes listed in this file (one id a line, or democli report's JSON); drop the rest.",
    ),
    drop_ids: Optional[Path] = typer.Option(
        None, "--drop-ids", help="Drop the episodes listed in this file (one id a line, or democli report's JSON)."
    ),
    given=None,  # the input and run options, given by stage_options
    report=None,  # given by stage_options
) -> None:
    """Score episodes (success, smoothness, efficiency, duration, pauses); drop failures and the bottom share."""
    from democli.pipeline.filter import filter_episodes
    from democli.stages.filter import UNKNOWN

    result = filter_episodes(
        input,
        out=out,
        drop_bottom=drop_bottom,
        weights=weights,
        keep_failures=keep_failures,
        keep_ids=keep_ids,
        drop_ids=drop_ids,
        **given,
    )
    f = result.report["filter"]
    typer.echo(
        f"filter: kept {f['kept']}, dropped {f['removed']['failure']} failures and "
        f"{f['removed']['score']} by score" + (f", {f['removed']['list']} by list" if "list" in f["removed"] else ""),
        err=True,
    )
    for variant, basis in f["score_basis"].items():
        if len(basis["signals"]) < 2:
            group = "episodes without a task_variant" if variant == UNKNOWN else f"task variant {variant}"
            typer.echo(f"filter: {group}: {basis['reason']}", err=True)
    common.finish(result, report, f"wrote {result.out}")
