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
    follow_symlinks: bool = common.FOLLOW_SYMLINKS,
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
    from democli.pipeline.validate import validate as run_validate

    common.check_report_options(report_format, fail_on)
    with common.progress() as update:
        run = common.run_options(workers, executor, force, no_cache=no_cache, max_memory_mb=max_memory_mb,
                                 timeout=timeout, ray_address=ray_address, progress=update,
                                 follow_symlinks=follow_symlinks)
        result = run_validate(input, out=out, contract=contract, input_format=input_format,
                              select=parse_codes(select, "--select"), ignore=parse_codes(ignore, "--ignore"),
                              deep=deep, follow_symlinks=follow_symlinks, new_contract=new_contract,
                              against=against, run=run)
    common.finish(result, report_format, report_file, fail_on, f"wrote {result.out} ({result.episodes} episodes)")
