"""democli annotate auto | export | import | agreement"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from democli.cli import common
from democli.cli.app import _Group, app

annotate_app = typer.Typer(
    cls=_Group,
    no_args_is_help=True,
    help="Success labels and sub-task segments as per-episode sidecars: machine proposals, "
    "Label Studio round trips, agreement.",
)
app.add_typer(annotate_app, name="annotate")


@annotate_app.command("auto")
@common.stage_options("annotate auto", input_format=False)
def auto_command(
    input: Path = typer.Argument(..., help="A version folder (or, without -o, any readable input)."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Write the version with the proposals here."),
    given=None,  # the input and run options, given by stage_options
    report=None,  # given by stage_options
) -> None:
    """Propose success (the contract's criterion) and sub-task segments (gripper changes, speed minima)."""
    from democli.pipeline.annotate import auto

    result = auto(input, out=out, **given)
    p = result.report["annotate"]["proposals"]
    typer.echo(
        f"annotate auto: success {p['success']}, failure {p['failure']}, unknown {p['unknown']}; "
        f"segmented {p['segmented']}",
        err=True,
    )
    common.finish(result, report, f"wrote {result.out}")


@annotate_app.command("export")
@common.stage_options("annotate export", report=False, input_format=False)
def export_command(
    input: Path = typer.Argument(..., help="A version folder."),
    out: Path = typer.Option(..., "-o", "--out", help="Folder for tasks.json, labeling_config.xml and videos/."),
    label_studio: bool = typer.Option(
        False, "--label-studio", help="Write a Label Studio import (the only format so far; required)."
    ),
    url_prefix: str = typer.Option(
        "/data/local-files/?d=",
        "--url-prefix",
        help="Prepended to videos/<id>.mp4 in each task (Label Studio local files: "
        "set LOCAL_FILES_DOCUMENT_ROOT to OUT).",
    ),
    video: bool = typer.Option(True, "--video/--no-video", help="Render each episode's cameras to MP4."),
    given=None,  # the input and run options, given by stage_options
) -> None:
    """Write a Label Studio project import: tasks with video and the machine proposals as predictions."""
    from democli.errors import UsageError
    from democli.pipeline.annotate import export_label_studio

    if not label_studio:
        raise UsageError("name the target format: --label-studio")
    result = export_label_studio(input, out=out, url_prefix=url_prefix, video=video, **given)
    a = result.report["annotate"]
    typer.echo(f"annotate export: {a['tasks']} tasks, {a['videos']} videos; wrote {result.out}", err=True)


@annotate_app.command("import")
def import_command(
    input: Path = typer.Argument(..., help="The version the tasks were exported from."),
    export_file: Path = typer.Argument(..., help="The Label Studio project's JSON export."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Write the version with the annotations here."),
    adjudicator: Optional[str] = typer.Option(
        None, "--adjudicator", help="This annotator's labels settle disagreements (email or user_ID)."
    ),
    contract: Optional[Path] = common.CONTRACT,
    report_format: str = common.REPORT_FORMAT,
    report_file: Optional[Path] = common.REPORT_FILE,
    fail_on: str = common.FAIL_ON,
    force: bool = common.FORCE,
    new_contract: bool = common.NEW_CONTRACT,
) -> None:
    """Merge a Label Studio JSON export into the sidecars, keeping every annotator's entry."""
    from democli.pipeline.annotate import import_label_studio

    report = common.report_output(input, report_format, report_file, fail_on)
    result = import_label_studio(
        input,
        export_file,
        out=out,
        adjudicator=adjudicator,
        contract=contract,
        new_contract=new_contract,
        run=common.run_options(0, "local", force),
    )
    a = result.report["annotate"]
    typer.echo(f"annotate import: {a['episodes']} episodes from {len(a['annotators'])} annotators", err=True)
    if a["unknown_episodes"]:
        shown = ", ".join(a["unknown_episodes"][:5])
        typer.echo(f"warning: {len(a['unknown_episodes'])} exported episodes are not in {input}: {shown}", err=True)
    common.finish(result, report, f"wrote {result.out}")


@annotate_app.command("agreement")
def agreement_command(
    input: Path = typer.Argument(..., help="A version folder with imported annotations."),
    tolerance: Optional[int] = typer.Option(
        None, "--tolerance", help="Boundary tolerance in frames (default: the contract's, else 5)."
    ),
    min_agreement: Optional[float] = typer.Option(
        None, "--min-agreement", help="Exit 1 below this success agreement (default: the contract's, else 0.95)."
    ),
    report_format: str = typer.Option(
        "table", "--report-format", metavar="table|json", help="table or json, to standard output."
    ),
    report_file: Optional[Path] = common.REPORT_FILE,
    contract: Optional[Path] = common.CONTRACT,
    new_contract: bool = common.NEW_CONTRACT,
) -> None:
    """Cohen's kappa and raw agreement on success, boundary agreement; exit 1 below the threshold."""
    from democli.pipeline.annotate import agreement

    common.check_choice(report_format, ("table", "json"), "--report-format")
    common.report_output(input, "json", report_file)
    result = agreement(
        input, contract=contract, new_contract=new_contract, tolerance=tolerance, threshold=min_agreement
    )
    text = json.dumps(result.report, indent=2, sort_keys=True) + "\n" if report_format == "json" else _table(result)
    if report_file is not None:
        common.write_report_file(report_file, text)
    else:
        typer.echo(text, nl=False)
    if not result.passed:
        raise typer.Exit(1)


def _pct(x) -> str:
    return "n/a" if x is None else f"{x:.1%}"


def _num(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def _table(result) -> str:
    a = result.agreement
    s, b = a["success"], a["boundaries"]
    lines = [
        f"annotators: {', '.join(a['annotators']) or 'none'}; episodes with annotations: {a['episodes']}",
        f"success: raw agreement {_pct(s['raw_agreement'])} over {s['comparisons']} pairwise comparisons, "
        f"kappa {_num(s['kappa'])} (threshold {result.threshold:.0%})",
    ]
    for p in a["pairs"]:
        lines.append(
            f"  {p['annotators'][0]} / {p['annotators'][1]}: {p['episodes']} episodes, raw "
            f"{_pct(p['raw_agreement'])}, kappa {_num(p['kappa'])}, boundaries "
            f"{_pct(p['boundary_agreement'])}"
        )
    lines.append(f"boundaries within ±{b['tolerance_frames']} frames: {_pct(b['agreement'])} of {b['comparisons']}")
    for label, row in b["by_label"].items():
        lines.append(f"  {label}: {row['agree']}/{row['comparisons']}")
    if a["disagreements"]:
        lines.append(f"to adjudicate ({len(a['disagreements'])}):")
        for d in a["disagreements"]:
            parts = []
            if d["success"]:
                parts.append("success " + ", ".join(f"{k}={v}" for k, v in sorted(d["success"].items())))
            for row in d["boundaries"]:
                parts.append(f"{row['label']} " + ", ".join(f"{k}={v}" for k, v in row.items() if k != "label"))
            lines.append(f"  {d['episode']}: {'; '.join(parts)}")
    verdict = (
        "ok"
        if result.passed
        else "BELOW THRESHOLD"
        if s["raw_agreement"] is not None
        else "no episode has success labels from two annotators"
    )
    lines.append(f"agreement: {verdict}")
    return "\n".join(lines) + "\n"
