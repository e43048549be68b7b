"""democli clean"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from democli.cli import common
from democli.cli.app import app


@app.command()
def clean(
    input: Path = typer.Argument(..., help="A version folder (with -o), or any readable input (report only)."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Write the cleaned version folder here."),
    drop_on: str = typer.Option("error", "--drop-on", help="Drop episodes with a finding at or above this "
                                                           "severity: error | warning."),
    repair: Optional[str] = typer.Option(None, "--repair", help="Safe repairs to apply, comma-separated: "
                                                                "quaternions, trim-idle, resample."),
    contract: Optional[Path] = common.CONTRACT,
    input_format: str = common.INPUT_FORMAT,
    report_format: str = common.REPORT_FORMAT,
    report_file: Optional[Path] = common.REPORT_FILE,
    fail_on: str = common.FAIL_ON,
    workers: Optional[int] = common.WORKERS,
    executor: str = common.EXECUTOR,
    force: bool = common.FORCE,
    new_contract: bool = common.NEW_CONTRACT,
    no_cache: bool = common.NO_CACHE,
    max_memory_mb: int = common.MAX_MEMORY,
    timeout: float = common.TIMEOUT,
) -> None:
    """Drop episodes with errors (or warnings) and apply opt-in safe repairs; with -o, write a version."""
    from democli.pipeline import RunOptions, default_workers
    from democli.pipeline.clean import clean as run_clean
    from democli.pipeline.clean import parse_repairs
    from democli.report import FORMATS, reaches
    from democli.stages.validate import worst_severity

    common.check_choice(report_format, FORMATS, "--report-format")
    common.check_choice(fail_on, ("error", "warning", "none"), "--fail-on")
    common.check_choice(drop_on, ("error", "warning"), "--drop-on")
    bar, update = common.progress_bar()
    run = RunOptions(workers=default_workers() if workers is None else workers, executor=executor,
                     max_memory_mb=max_memory_mb, timeout_s=timeout, force=force, progress=update,
                     **({"cache_dir": None} if no_cache else {}))
    if bar is not None:
        bar.start()
    try:
        result = run_clean(input, out=out, contract=contract, drop_on=drop_on, repairs=parse_repairs(repair),
                           input_format=input_format, new_contract=new_contract, run=run)
    finally:
        if bar is not None:
            bar.stop()
    common.emit_report(result.report, report_format, report_file, fail_on)
    verb = "dropped" if result.out is not None else "would drop"
    typer.echo(f"clean: {verb} {len(result.removed)} episodes, "
               f"{'repaired' if result.out is not None else 'would repair'} {len(result.report['repaired'])}"
               f" (checks {result.checks})", err=True)
    if result.out is not None:
        typer.echo(f"wrote {result.out} ({result.episodes} episodes)", err=True)
        return
    worst = worst_severity(result.report)
    if worst is not None and reaches(worst, fail_on):
        raise typer.Exit(1)
