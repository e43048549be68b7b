"""Option bundles shared by stages, and report output.

``stage_options`` declares the input options, the run options (and the report options) once: a
stage command lists only its own options and receives ``given`` (the input options and ``run``, a
RunOptions, as keyword arguments for its pipeline function) and ``report`` (ReportOutput).
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional

import typer

REPORT_FORMAT = typer.Option(
    "lines",
    "--report-format",
    metavar="lines|table|json|junit|github",
    help="lines (one per finding: PATH:EPISODE:FRAMES CODE message), table, json, junit or github, to standard output.",
)
STATISTICS = typer.Option(False, "--statistics", help="With lines: a count per rule code instead of every finding.")
REPORT_FILE = typer.Option(None, "--report-file", help="Write the report to this file instead of standard output.")
FAIL_ON = typer.Option(
    "error",
    "--fail-on",
    metavar="error|warning|none",
    help="Without -o: exit 1 when a finding reaches this severity (error | warning | none).",
)
CONTRACT = typer.Option(
    None, "--contract", help="The contract YAML; default: the input version's, else IN/contract.yaml."
)
INPUT_FORMAT = typer.Option(
    "auto",
    "--input-format",
    metavar="auto|canonical|grouped|robomimic|aloha|lerobot|rlds|diffusion-policy",
    help="Layout of IN: auto, canonical, grouped, robomimic, aloha, lerobot, rlds or diffusion-policy.",
)
WORKERS = typer.Option(None, "--workers", "-j", help="Worker processes (default: one per core; 0 runs in-process).")
EXECUTOR = typer.Option(
    "local", "--executor", metavar="local|ray", help="Where the map runs: local (a process pool) or ray."
)
RAY_ADDRESS = typer.Option(
    None,
    "--ray-address",
    help="With --executor ray: auto or HOST:PORT of a running cluster (default: start one on this machine).",
)
FORCE = typer.Option(False, "--force", help="Replace OUT if it exists.")
NEW_CONTRACT = typer.Option(False, "--new-contract", help="Accept a contract unlike the one recorded in IN.")
NO_CACHE = typer.Option(False, "--no-cache", help="Neither read nor write the result cache.")
MAX_MEMORY = typer.Option(4096, "--max-memory-mb", help="Address-space limit per worker, MB.")
TIMEOUT = typer.Option(600.0, "--timeout", help="Time limit per episode, seconds.")
FOLLOW_SYMLINKS = typer.Option(False, "--follow-symlinks", help="Follow episode symlinks that lead outside IN.")


SELECT = typer.Option(None, "--select", help="Only these rule codes or prefixes in the report (V101,T).")
IGNORE = typer.Option(None, "--ignore", help="Leave these rule codes or prefixes out of the report.")

# name -> (annotation, typer option): the run options every stage that maps over episodes takes.
_RUN_PARAMS: dict[str, tuple[Any, Any]] = {
    "workers": (Optional[int], WORKERS),
    "executor": (str, EXECUTOR),
    "ray_address": (Optional[str], RAY_ADDRESS),
    "max_memory_mb": (int, MAX_MEMORY),
    "timeout": (float, TIMEOUT),
    "follow_symlinks": (bool, FOLLOW_SYMLINKS),
    "force": (bool, FORCE),
    "no_cache": (bool, NO_CACHE),
    "select": (Optional[str], SELECT),
    "ignore": (Optional[str], IGNORE),
}
_INPUT_PARAMS: dict[str, tuple[Any, Any]] = {
    "contract": (Optional[Path], CONTRACT),
    "new_contract": (bool, NEW_CONTRACT),
    "input_format": (str, INPUT_FORMAT),
}
_REPORT_PARAMS: dict[str, tuple[Any, Any]] = {
    "report_format": (str, REPORT_FORMAT),
    "report_file": (Optional[Path], REPORT_FILE),
    "fail_on": (str, FAIL_ON),
    "statistics": (bool, STATISTICS),
}


@dataclass(frozen=True)
class ReportOutput:
    """Where and how a stage's report goes: --report-format, --report-file, --fail-on."""

    format: str = "lines"
    file: Optional[Path] = None
    fail_on: str = "error"
    input: Optional[Path] = None  # the stage's IN: findings' lines name its episode files
    statistics: bool = False


def stage_options(stage: str, *, report: bool = True, cache: bool = True, input_format: bool = True) -> Callable:
    """Add the input options (--contract, --new-contract, --input-format), the run options
    and, with ``report``, the report options to a stage command.

    The command declares ``given=None`` (and ``report=None``); ``given`` becomes the keyword
    arguments every pipeline function takes — ``contract``, ``new_contract`` (and
    ``input_format``) as the user gave them and ``run``, a RunOptions with a progress bar
    labelled ``stage`` — which the command passes on as ``**given`` (``report``: a checked
    ReportOutput). Its first parameter is the input: a --report-file inside it is refused before anything runs. ``cache=False``: the
    stage never uses the result cache (no --no-cache); ``input_format=False``: the input is a
    version folder, whose layout is known."""

    def wrap(func: Callable) -> Callable:
        sig = inspect.signature(func)
        inputs = dict(_INPUT_PARAMS)
        if not input_format:
            del inputs["input_format"]
        own = [p for p in sig.parameters.values() if p.name not in ("given", "report")]
        own += [
            inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=ann)
            for name, (ann, option) in inputs.items()
        ]
        added = dict(_RUN_PARAMS)
        if not cache:
            del added["no_cache"]
        if report:
            added.update(_REPORT_PARAMS)
        params = own + [
            inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=ann)
            for name, (ann, option) in added.items()
        ]
        input_name = own[0].name

        @functools.wraps(func)
        def command(**kwargs: Any) -> Any:
            values = {name: kwargs.pop(name) for name in added}
            if report:
                kwargs["report"] = report_output(
                    kwargs[input_name],
                    values["report_format"],
                    values["report_file"],
                    values["fail_on"],
                    statistics=values["statistics"],
                )
            with progress(stage) as update:
                run = run_options(
                    values["workers"],
                    values["executor"],
                    values["force"],
                    no_cache=values.get("no_cache", True),
                    max_memory_mb=values["max_memory_mb"],
                    timeout=values["timeout"],
                    ray_address=values["ray_address"],
                    progress=update,
                    follow_symlinks=values["follow_symlinks"],
                    select=values["select"],
                    ignore=values["ignore"],
                )
                kwargs["given"] = {**{name: kwargs.pop(name) for name in inputs}, "run": run}
                return func(**kwargs)

        command.__signature__ = sig.replace(parameters=params)  # type: ignore[attr-defined]
        command.__annotations__ = {
            **func.__annotations__,
            **{name: ann for name, (ann, _) in {**inputs, **added}.items()},
        }
        for name in ("given", "report"):
            command.__annotations__.pop(name, None)
        return command

    return wrap


def report_output(
    input_path: Path,
    report_format: str,
    report_file: Optional[Path],
    fail_on: str = "error",
    statistics: bool = False,
) -> ReportOutput:
    """The checked report options; a --report-file inside the input is refused."""
    from democli.pipeline import check_output

    check_report_options(report_format, fail_on)
    inputs = list(input_path) if isinstance(input_path, (list, tuple)) else [input_path]  # merge: several
    for path in inputs:
        check_output(path, report_file, "--report-file")
    # Episode files are named from one input; a merge's report names its episodes by their new ids.
    return ReportOutput(report_format, report_file, fail_on, inputs[0] if len(inputs) == 1 else None, statistics)


def check_choice(value: str, choices: tuple[str, ...], option: str) -> str:
    from democli.errors import UsageError

    if value not in choices:
        raise UsageError(f"{option} must be one of {', '.join(choices)}; got {value!r}")
    return value


def check_report_options(report_format: str, fail_on: str = "error") -> None:
    from democli.report import FORMATS

    check_choice(report_format, FORMATS, "--report-format")
    check_choice(fail_on, ("error", "warning", "none"), "--fail-on")


def run_options(
    workers: Optional[int] = None,
    executor: str = "local",
    force: bool = False,
    *,
    no_cache: bool = False,
    max_memory_mb: Optional[int] = 4096,
    timeout: Optional[float] = 600.0,
    ray_address: Optional[str] = None,
    progress=None,
    follow_symlinks: bool = False,
    select: Optional[str] = None,
    ignore: Optional[str] = None,
):
    """The RunOptions every stage takes from its command line."""
    from democli.checks import parse_codes
    from democli.errors import UsageError
    from democli.pipeline import RunOptions, default_workers

    if workers is not None and workers < 0:
        raise UsageError(f"--workers must be 0 (in-process) or more; got {workers}")
    if max_memory_mb is not None and max_memory_mb <= 0:
        raise UsageError(f"--max-memory-mb must be above 0; got {max_memory_mb}")
    if timeout is not None and not timeout > 0:
        raise UsageError(f"--timeout must be above 0 seconds; got {timeout:g}")
    return RunOptions(
        workers=default_workers() if workers is None else workers,
        executor=executor,
        ray_address=ray_address,
        max_memory_mb=max_memory_mb,
        timeout_s=timeout,
        force=force,
        progress=progress,
        follow_symlinks=follow_symlinks,
        select=parse_codes(select, "--select"),
        ignore=parse_codes(ignore, "--ignore"),
        **({"cache_dir": None} if no_cache else {}),
    )


@contextlib.contextmanager
def progress(stage: str = "episodes"):
    """Yields a progress callback: a rich bar labelled with the stage on a terminal, None otherwise."""
    bar, update = progress_bar(stage)
    if bar is not None:
        bar.start()
    try:
        yield update
    finally:
        if bar is not None:
            bar.stop()


def finish(result, report: ReportOutput, out_message: str) -> None:
    """Emit the report; with -o say what was written, else exit 1 when a finding reaches --fail-on."""
    from democli.report import reaches
    from democli.stages.validate import worst_severity

    fail_on = report.fail_on
    emit_report(result.report, report.format, report.file, fail_on, report.input, report.statistics)
    if result.out is not None:
        typer.echo(out_message, err=True)
        return
    worst = worst_severity(result.report)
    if worst is not None and reaches(worst, fail_on):
        raise typer.Exit(1)


def progress_bar(stage: str = "episodes"):
    """A rich progress bar on a terminal; None (no output) when stderr is not one."""
    if not sys.stderr.isatty():
        return None, None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        transient=True,
    )
    task = bar.add_task(stage, total=None)

    def update(done: int, total: int) -> None:
        bar.update(task, completed=done, total=total)

    return bar, update


def write_report_file(path: Path, text: str) -> None:
    """--report-file: written whole beside itself and renamed into place (fsync, OUT's lock)."""
    from democli.version import write_file_atomically

    write_file_atomically(path, text)


def episode_files(input_path: Optional[Path], report: dict) -> dict[str, str]:
    """Episode id -> the file it lives in (as the user would type it), for the findings' lines
    and GitHub annotations: from a version's manifest, else from the input's listing; {} when
    the input cannot be listed again (the lines then name the input)."""
    from democli.errors import DemocliError
    from democli.version import MANIFEST, read_manifest

    wanted = {f["episode"] for f in report["findings"] if f["episode"]}
    if input_path is None or not wanted:
        return {}
    root = Path(input_path)
    try:
        if (root / MANIFEST).is_file():
            pairs = [(e["id"], e["source"]["path"]) for e in read_manifest(root)["episodes"]]
        elif root.is_file():
            return {e: str(root) for e in wanted}
        else:
            from democli.formats import open_input

            inp = open_input(root)
            root = inp.root
            pairs = [(ref.id, ref.path) for ref in inp.refs]
    except (DemocliError, OSError, KeyError, TypeError):
        return {}
    return {i: (root / p).as_posix() for i, p in pairs if i in wanted}


def emit_report(
    report: dict,
    fmt: str,
    report_file: Optional[Path],
    fail_on: str,
    input_path: Optional[Path] = None,
    statistics: bool = False,
) -> None:
    """The report to --report-file (then its summary line to standard output) or to standard
    output: ``table`` is a rich table on a terminal and plain aligned text otherwise."""
    from rich.console import Console

    from democli.report import render_table, render_text, summary_line

    files = episode_files(input_path, report) if fmt in ("lines", "github") else {}
    root = str(input_path) if input_path is not None else "."
    if report_file is not None:
        write_report_file(report_file, render_text(report, fmt, fail_on, files, root, statistics))
        typer.echo(summary_line(report))
        return
    if fmt == "table" and sys.stdout.isatty():
        render_table(report, Console(soft_wrap=False))
    else:
        sys.stdout.write(render_text(report, fmt, fail_on, files, root, statistics))
