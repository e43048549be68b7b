"""democli trim"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from democli.cli import common
from democli.cli.app import app


@app.command()
@common.stage_options("trim")
def trim(
    input: Path = typer.Argument(..., help="A version folder (with -o), or any readable input (report only)."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Write the trimmed version folder here."),
    inside: bool = typer.Option(False, "--inside", help="Also shorten idle stretches inside an episode."),
    keep_pause: Optional[float] = typer.Option(
        None, "--keep-pause", help="With --inside: seconds of each inner idle stretch to keep (default 0.5)."
    ),
    given=None,  # the input and run options, given by stage_options
    report=None,  # given by stage_options
) -> None:
    """Cut idle stretches (T107's idle) at each episode's start and end, and with --inside within it."""
    from democli.pipeline.trim import trim as run_trim

    result = run_trim(
        input,
        out=out,
        inside=inside,
        keep_pause_s=keep_pause,
        **given,
    )
    t = result.report["trim"]
    verb = "cut" if result.out is not None else "would cut"
    typer.echo(
        f"trim: {verb} {t['frames_removed']} frames ({t['seconds_removed']:.1f} s) from {t['trimmed']} episodes",
        err=True,
    )
    common.finish(result, report, f"wrote {result.out} ({result.episodes} episodes)")
