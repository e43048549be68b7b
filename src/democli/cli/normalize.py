"""democli normalize"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from democli.cli import common
from democli.cli.app import app


@app.command()
@common.stage_options("normalize")
def normalize(
    input: Path = typer.Argument(..., help="A version folder with splits.json."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Write the new version (with stats.json) here."),
    all_episodes: bool = typer.Option(
        False, "--all-episodes", help="Use every episode, not only train (recorded in stats.json)."
    ),
    given=None,  # the input and run options, given by stage_options
    report=None,  # given by stage_options
) -> None:
    """Per-feature statistics (LeRobot's keys) over the train split; episode files are never rewritten."""
    from democli.pipeline.normalize import normalize as run_normalize

    result = run_normalize(
        input,
        out=out,
        all_episodes=all_episodes,
        **given,
    )
    typer.echo(
        f"normalize: {len(result.stats['features'])} features over {result.stats['episode_count']} "
        f"{result.stats['episodes']} episodes",
        err=True,
    )
    common.finish(result, report, f"wrote {result.out}")
