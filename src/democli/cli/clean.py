"""democli clean"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from democli.cli import common
from democli.cli.app import app


@app.command()
@common.stage_options("clean")
def clean(
    input: Path = typer.Argument(..., help="A version folder (with -o), or any readable input (report only)."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Write the cleaned version folder here."),
    drop_on: str = typer.Option(
        "error",
        "--drop-on",
        metavar="error|warning",
        help="Drop episodes with a finding at or above this severity: error | warning.",
    ),
    repair: Optional[str] = typer.Option(
        None,
        "--repair",
        help="Safe repairs to apply, comma-separated: cast, quaternions, resample, retime, trim-idle (docs/clean.md).",
    ),
    max_bridge: Optional[float] = typer.Option(
        None,
        "--max-bridge",
        help="The longest step (seconds) --repair resample may bridge on the control clock (default 5 periods).",
    ),
    given=None,  # the input and run options, given by stage_options
    report=None,  # given by stage_options
) -> None:
    """Drop episodes with errors (or warnings) and apply opt-in safe repairs; with -o, write a version."""
    from democli.pipeline.clean import clean as run_clean
    from democli.pipeline.clean import parse_repairs

    common.check_choice(drop_on, ("error", "warning"), "--drop-on")
    result = run_clean(
        input,
        out=out,
        drop_on=drop_on,
        repairs=parse_repairs(repair),
        max_bridge_s=max_bridge,
        **given,
    )
    verb = "dropped" if result.out is not None else "would drop"
    typer.echo(
        f"clean: {verb} {len(result.removed)} episodes, "
        f"{'repaired' if result.out is not None else 'would repair'} {len(result.report['repaired'])}"
        f" (checks {result.checks})",
        err=True,
    )
    common.finish(result, report, f"wrote {result.out} ({result.episodes} episodes)")
