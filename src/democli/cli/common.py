"""Option bundles shared by stages, and report output."""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import Optional

import typer

REPORT_FORMAT = typer.Option("table", "--report-format", help="table | json | junit | github, to standard output.")
REPORT_FILE = typer.Option(None, "--report-file", help="Write the report to this file instead of standard output.")
FAIL_ON = typer.Option("error", "--fail-on", help="Without -o: exit 1 when a finding reaches this severity "
                                                  "(error | warning | none).")
CONTRACT = typer.Option(None, "--contract", help="The contract YAML; default: the input version's, "
                                                 "else IN/contract.yaml.")
INPUT_FORMAT = typer.Option("auto", "--input-format", help="Layout of IN: auto, canonical, grouped, robomimic, "
                                                              "aloha, lerobot or rlds.")
WORKERS = typer.Option(None, "--workers", "-j", help="Worker processes (default: one per core; 0 runs in-process).")
EXECUTOR = typer.Option("local", "--executor", help="Where the map runs: local (a process pool) or ray.")
RAY_ADDRESS = typer.Option(None, "--ray-address", help="With --executor ray: auto or HOST:PORT of a running "
                                                       "cluster (default: start one on this machine).")
FORCE = typer.Option(False, "--force", help="Replace OUT if it exists.")
NEW_CONTRACT = typer.Option(False, "--new-contract", help="Accept a contract unlike the one recorded in IN.")
NO_CACHE = typer.Option(False, "--no-cache", help="Neither read nor write the result cache.")
MAX_MEMORY = typer.Option(4096, "--max-memory-mb", help="Address-space limit per worker, MB.")
TIMEOUT = typer.Option(600.0, "--timeout", help="Time limit per episode, seconds.")
FOLLOW_SYMLINKS = typer.Option(False, "--follow-symlinks", help="Follow episode symlinks that lead outside IN.")


def check_choice(value: str, choices: tuple[str, ...], option: str) -> str:
    from democli.errors import UsageError

    if value not in choices:
        raise UsageError(f"{option} must be one of {', '.join(choices)}; got {value!r}")
    return value


def check_report_options(report_format: str, fail_on: str = "error") -> None:
    from democli.report import FORMATS

    check_choice(report_format, FORMATS, "--report-format")
    check_choice(fail_on, ("error", "warning", "none"), "--fail-on")


def run_options(workers: Optional[int] = None, executor: str = "local", force: bool = False, *,
                no_cache: bool = False, max_memory_mb: Optional[int] = 4096, timeout: Optional[float] = 600.0,
                ray_address: Optional[str] = None, progress=None, follow_symlinks: bool = False):
    """The RunOptions every stage takes from its command line."""
    from democli.pipeline import RunOptions, default_workers

    return RunOptions(workers=default_workers() if workers is None else workers, executor=executor,
                      ray_address=ray_address, max_memory_mb=max_memory_mb, timeout_s=timeout, force=force,
                      progress=progress, follow_symlinks=follow_symlinks,
                      **({"cache_dir": None} if no_cache else {}))


@contextlib.contextmanager
def progress():
    """Yields a progress callback: a rich bar on a terminal, None otherwise."""
    bar, update = progress_bar()
    if bar is not None:
        bar.start()
    try:
        yield update
    finally:
        if bar is not None:
            bar.stop()


def finish(result, report_format: str, report_file: Optional[Path], fail_on: str, out_message: str) -> None:
    """Emit the report; with -o say what was written, else exit 1 when a finding reaches fail_on."""
    from democli.report import reaches
    from democli.stages.validate import worst_severity

    emit_report(result.report, report_format, report_file, fail_on)
    if result.out is not None:
        typer.echo(out_message, err=True)
        return
    worst = worst_severity(result.report)
    if worst is not None and reaches(worst, fail_on):
        raise typer.Exit(1)


def progress_bar():
    """A rich progress bar on a terminal; None (no output) when stderr is not one."""
    if not sys.stderr.isatty():
        return None, None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(TextColumn("[progress.description]{task.description}"), BarColumn(),
                   MofNCompleteColumn(), TimeRemainingColumn(), transient=True)
    task = bar.add_task("episodes", total=None)

    def update(done: int, total: int) -> None:
        bar.update(task, completed=done, total=total)

    return bar, update


def emit_report(report: dict, fmt: str, report_file: Optional[Path], fail_on: str) -> None:
    from rich.console import Console

    from democli.report import render_table, render_text, summary_line

    if report_file is not None:
        if fmt == "table":
            with open(report_file, "w", encoding="utf-8") as fh:
                render_table(report, Console(file=fh, width=160, no_color=True))
        else:
            Path(report_file).write_text(render_text(report, fmt, fail_on), encoding="utf-8")
        typer.echo(summary_line(report))
        return
    if fmt == "table":
        render_table(report, Console(soft_wrap=False))
    else:
        sys.stdout.write(render_text(report, fmt, fail_on))
