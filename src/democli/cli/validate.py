"""democli validate"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from democli.cli import common
from democli.cli.app import app


@app.command()
def validate(
    input: Path = typer.Argument(..., help="Raw episode folder, an episode file, or a version folder."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Write the first version folder here."),
    contract: Optional[Path] = common.CONTRACT,
    input_format: str = common.INPUT_FORMAT,
    report_format: str = common.REPORT_FORMAT,
    report_file: Optional[Path] = common.REPORT_FILE,
    fail_on: str = common.FAIL_ON,
    select: Optional[str] = typer.Option(None, "--select", help="Only these rule codes or prefixes (V101,T)."),
    ignore: Optional[str] = typer.Option(None, "--ignore", help="Skip these rule codes or prefixes."),
    deep: bool = typer.Option(False, "--deep", help="Also decompress every image frame."),
    against: Optional[Path] = typer.Option(None, "--against", help="An existing version: use its contract and "
                                           "report episodes that duplicate one of its episodes."),
    follow_symlinks: bool = typer.Option(False, "--follow-symlinks",
                                         help="Follow episode symlinks that lead outside IN."),
    workers: Optional[int] = common.WORKERS,
    executor: str = common.EXECUTOR,
    ray_address: Optional[str] = common.RAY_ADDRESS,
    force: bool = common.FORCE,
    new_contract: bool = common.NEW_CONTRACT,
    no_cache: bool = common.NO_CACHE,
    max_memory_mb: int = common.MAX_MEMORY,
    timeout: float = common.TIMEOUT,
) -> None:
    """Check every episode against the contract; with -o, write the first version folder."""
    from democli.checks import parse_codes
    from democli.pipeline import RunOptions, default_workers
    from democli.pipeline.validate import validate as run_validate
    from democli.report import FORMATS, reaches
    from democli.stages.validate import worst_severity

    common.check_choice(report_format, FORMATS, "--report-format")
    common.check_choice(fail_on, ("error", "warning", "none"), "--fail-on")
    bar, update = common.progress_bar()
    run = RunOptions(workers=default_workers() if workers is None else workers, executor=executor,
                     ray_address=ray_address, max_memory_mb=max_memory_mb, timeout_s=timeout, force=force, progress=update,
                     **({"cache_dir": None} if no_cache else {}))
    if bar is not None:
        bar.start()
    try:
        result = run_validate(input, out=out, contract=contract, input_format=input_format,
                              select=parse_codes(select, "--select"), ignore=parse_codes(ignore, "--ignore"),
                              deep=deep, follow_symlinks=follow_symlinks, new_contract=new_contract,
                              against=against, run=run)
    finally:
        if bar is not None:
            bar.stop()
    common.emit_report(result.report, report_format, report_file, fail_on)
    if result.out is not None:
        typer.echo(f"wrote {result.out} ({result.episodes} episodes)", err=True)
        return
    worst = worst_severity(result.report)
    if worst is not None and reaches(worst, fail_on):
        raise typer.Exit(1)
