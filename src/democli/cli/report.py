"""democli report"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from democli.cli import common
from democli.cli.app import app


@app.command("report")
@common.stage_options("report", report=False, cache=False, input_format=False)
def report_cmd(
    version: Path = typer.Argument(..., help="A version folder."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Write the self-contained HTML report here."),
    report_format: str = typer.Option(
        "table",
        "--report-format",
        metavar="table|json",
        help="table (a short summary) | json (every figure's numbers), to standard output.",
    ),
    report_file: Optional[Path] = common.REPORT_FILE,
    given=None,  # the input and run options, given by stage_options
) -> None:
    """Figures of a version: histograms, workspace and coverage, operators, quality, splits and
    statistics, as one HTML page (-o) or as JSON for dashboards; nothing in the version changes."""
    from democli.pipeline.report import render_json, report
    from democli.summary import operators_text

    common.check_choice(report_format, ("table", "json"), "--report-format")
    if out is not None and out.suffix.lower() not in (".html", ".htm"):
        from democli.errors import UsageError

        raise UsageError(
            f"-o {out}: the report is an HTML page; name it *.html", hint="for the numbers use --report-format json"
        )
    from democli.pipeline import check_output

    check_output(version, report_file, "--report-file")
    result = report(version, out=out, force=given["run"].force, **given)
    doc = result.document
    if report_format == "json":
        text = render_json(doc)
        if report_file is not None:
            common.write_report_file(report_file, text)
        else:
            typer.echo(text, nl=False)
    else:
        s = doc["summary"]
        lines = [
            f"report: {s['episodes']} episodes, {s['frames']} frames, {s['hours']:.2f} h "
            f"(contract {doc['contract']['name']} {doc['contract']['version']})",
            "  findings   " + (", ".join(f"{v} {k}" for k, v in doc["findings"]["by_severity"].items()) or "none"),
            f"  coverage   {len(doc['coverage']['under_filled'])} of {len(doc['coverage']['cells'])} cells "
            f"under min_per_cell {doc['coverage']['min_per_cell']}",
            "  operators  " + operators_text(doc["operators"]),
        ]
        flagged = [
            f"{p}[{d['dim']}]"
            for p, e in doc["histograms"].items()
            for d in e["dims"]
            if d.get("saturated") or d.get("bimodal")
        ]
        lines.append("  dimensions " + (", ".join(flagged) or "none") + " saturated or bimodal")
        worst = doc["findings"]["worst"]
        if worst:
            lines.append(f"  worst      {', '.join(w['episode'] for w in worst)}; to drop them:")
            lines.append(f"    {doc['findings']['drop_command']}")
        text = "\n".join(lines) + "\n"
        if report_file is not None:
            common.write_report_file(report_file, text)
        else:
            typer.echo(text, nl=False)
    for f in result.failures:
        typer.echo(f"warning: {f['episode']} could not be read and is left out: {f['message']}", err=True)
    if result.out is not None:
        typer.echo(f"wrote {result.out}", err=True)
