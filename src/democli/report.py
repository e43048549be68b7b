"""Render a stage report (DESIGN §5) as a table, JSON, JUnit XML or GitHub annotations."""

from __future__ import annotations

import json
import re
from typing import Any
from xml.sax.saxutils import quoteattr

from democli.checks.base import SEVERITY_ORDER

# The shape of every JSON report democli writes (reports/<stage>.json, removed.json, the figures'
# document of ``democli report``): bumped when a top-level key is added, removed or changes
# meaning. docs/reports.md documents it; tests/test_cli_surface.py pins the keys per stage.
REPORT_SCHEMA = 1

FORMATS = ("lines", "table", "json", "junit", "github")
TABLE_ROWS = 200


def reaches(severity: str, fail_on: str) -> bool:
    return fail_on != "none" and SEVERITY_ORDER[severity] >= SEVERITY_ORDER[fail_on]


def episode_counts(findings: list[dict[str, Any]], checked: int) -> dict[str, int]:
    """The report's ``episodes`` block: episodes with errors and with warnings, and the
    dataset-level findings (no episode: a stray or missing file, a declared dtype) counted
    apart, so a report never reads "0 with errors" while such errors exist."""
    errs = {f["episode"] for f in findings if f["episode"] is not None and f["severity"] == "error"}
    warns = {f["episode"] for f in findings if f["episode"] is not None and f["severity"] == "warning"}
    return {
        "checked": checked,
        "with_errors": len(errs),
        "with_warnings": len(warns),
        "dataset_errors": sum(1 for f in findings if f["episode"] is None and f["severity"] == "error"),
        "dataset_warnings": sum(1 for f in findings if f["episode"] is None and f["severity"] == "warning"),
    }


def counts_text(e: dict[str, Any]) -> str:
    """``2 with errors, 1 with warnings`` and, when there are any, the dataset-level errors and warnings."""
    text = f"{e['with_errors']} with errors, {e['with_warnings']} with warnings"
    extra = [
        f"{e[k]} dataset-level {k.split('_')[1][:-1] if e[k] == 1 else k.split('_')[1]}"
        for k in ("dataset_errors", "dataset_warnings")
        if e.get(k)
    ]
    return text + (f" ({', '.join(extra)})" if extra else "")


def contract_text(c: dict[str, Any] | None) -> str:
    """``contract NAME VERSION``, or ``no contract`` for a stage run without one."""
    if not c or c.get("name") in (None, "(none)"):
        return "no contract"
    return f"contract {c['name']} {c['version']}"


def summary_line(report: dict[str, Any]) -> str:
    e = report["episodes"]
    n = len(report["findings"])
    return (
        f"{report['stage']}: {e['checked']} episodes checked, {counts_text(e)}, "
        f"{n} finding{'' if n == 1 else 's'} ({contract_text(report['contract'])})"
    )


def frames_text(frames) -> str:
    if not frames:
        return "-"
    a, b = frames
    return str(a) if a == b else f"{a}-{b}"


def by_episode(findings: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Findings grouped by episode in id order, dataset-level ones last; order kept within one."""
    return sorted(findings, key=lambda f: (f["episode"] is None, f["episode"] or ""))


def finding_path(f: dict[str, Any], files: dict[str, str], root: str) -> str:
    """The file a finding belongs to: its episode's file where known, else the input."""
    return files.get(f["episode"] or "", root)


def render_lines(
    report: dict[str, Any], files: dict[str, str] | None = None, root: str = ".", statistics: bool = False
) -> str:
    """One line per finding, ``PATH:EPISODE:FRAMES CODE message``, grouped by episode, then the
    one-line summary; ``statistics``: a count per rule code instead of the lines."""
    files = files or {}
    findings = report["findings"]
    if statistics:
        from democli.checks import REGISTRY

        counts: dict[str, int] = {}
        for f in findings:
            counts[f["code"]] = counts.get(f["code"], 0) + 1
        rows = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
        width = max((len(str(n)) for _, n in rows), default=1)
        severity = {f["code"]: f["severity"] for f in findings}
        lines = [
            f"{n:>{width}}  {code}  {severity[code]:<7}  {REGISTRY[code].name if code in REGISTRY else ''}".rstrip()
            for code, n in rows
        ]
    else:
        lines = [
            f"{finding_path(f, files, root)}:{f['episode'] or '(dataset)'}:{frames_text(f['frames'])} "
            f"{f['code']} {one_line(f['message'])}"
            for f in by_episode(findings)
        ]
    return "\n".join(lines + [summary_line(report)]) + "\n"


def one_line(text: str) -> str:
    return " ".join(str(text).split())


# The contract's top-level keys a rule's threshold can live under (DESIGN §4).
_CONTRACT_FIELD = re.compile(
    r"``((?:quality|timestamps|coverage|metadata|split|normalize|export)(?:\.[a-z_]+)+"
    r"|control_hz|duration_s)``"
)


def explain_rule(rule) -> str:
    """``democli rules CODE``: the rule's docstring (what, why, its example) and, generated where
    the docstring has none, the contract fields that set its thresholds, an example pointer and
    how to silence it or change its severity."""
    from democli.checks.base import plain

    doc = rule.doc
    out = [f"{rule.code} {rule.name} (default severity {rule.severity}, {rule.scope} rule)", "", plain(doc), ""]
    fields = list(dict.fromkeys(_CONTRACT_FIELD.findall(doc)))
    out.append(
        "Thresholds: "
        + (", ".join(f"contract {f}" for f in fields) if fields else "none; the rule has no setting in the contract")
        + "."
    )
    if "Bad:" not in doc:
        out.append(f"Example: tests/rules/{rule.code}.py holds an episode that fails this rule and one that passes.")
    out += [
        "Silence: in the contract, rules: {%s: off} (or another severity: error, warning, info);" % rule.code,
        f"  for one run, --ignore {rule.code} (or --select to keep only some codes).",
        "",
    ]
    return "\n".join(out)


def render_json(report: dict[str, Any]) -> str:
    return json.dumps(report, sort_keys=True, indent=2, ensure_ascii=False) + "\n"


def _where(f: dict[str, Any]) -> str:
    parts = [f["episode"] or "(dataset)"]
    if f["key"]:
        parts.append(f["key"])
    if f["frames"]:
        a, b = f["frames"]
        parts.append(f"frame {a}" if a == b else f"frames {a}-{b}")
    return " ".join(parts)


def render_github(report: dict[str, Any], files: dict[str, str] | None = None, root: str = ".") -> str:
    """GitHub Actions workflow commands: one annotation per finding, attached to its episode's file."""

    def esc(text: str) -> str:
        return text.replace("%", "%25").replace("\r", "%0D").replace("\n", "%0A")

    def prop(text: str) -> str:
        return esc(text).replace(":", "%3A").replace(",", "%2C")

    files = files or {}
    level = {"error": "error", "warning": "warning", "info": "notice"}
    lines = [
        f"::{level[f['severity']]} file={prop(finding_path(f, files, root))},title={prop(f['code'])}::"
        f"{esc(_where(f) + ': ' + f['message'])}"
        for f in by_episode(report["findings"])
    ]
    lines.append(summary_line(report))
    return "\n".join(lines) + "\n"


def render_junit(report: dict[str, Any], fail_on: str = "error") -> str:
    """JUnit XML: a test case per episode; findings at or above fail_on are its failures."""
    by_episode: dict[str, list[dict]] = {}
    for f in report["findings"]:
        by_episode.setdefault(f["episode"] or "(dataset)", []).append(f)
    names = sorted(by_episode)
    checked = report["episodes"]["checked"]
    failures = sum(1 for n in names if any(reaches(f["severity"], fail_on) for f in by_episode[n]))
    stage = report["stage"]
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<testsuites name="democli" tests="{max(checked, len(names))}" failures="{failures}">',
        f'  <testsuite name={quoteattr("democli " + stage)} tests="{max(checked, len(names))}" '
        f'failures="{failures}" errors="0" skipped="0">',
    ]
    for name in names:
        out.append(f"    <testcase classname={quoteattr('democli.' + stage)} name={quoteattr(name)}>")
        notes = []
        for f in by_episode[name]:
            text = f"{f['code']} {_where(f)}: {f['message']}"
            if reaches(f["severity"], fail_on):
                out.append(
                    f"      <failure type={quoteattr(f['code'])} message={quoteattr(f['message'])}>"
                    f"{_xml_text(text)}</failure>"
                )
            else:
                notes.append(f"{f['severity']}: {text}")
        if notes:
            out.append(f"      <system-out>{_xml_text(chr(10).join(notes))}</system-out>")
        out.append("    </testcase>")
    if checked > len(names):
        out.append(
            f"    <testcase classname={quoteattr('democli.' + stage)} "
            f"name={quoteattr(f'{checked - len(names)} episodes without findings')}/>"
        )
    out += ["  </testsuite>", "</testsuites>"]
    return "\n".join(out) + "\n"


def _xml_text(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def render_table(report: dict[str, Any], console, plain: bool = False) -> None:
    """Rich tables on a console: counts by rule, then the findings themselves; ``plain``: aligned
    columns without box drawing or wrapping (for a file or a pipe; give the console a wide width)."""
    from rich import box as boxes
    from rich.markup import escape
    from rich.table import Table

    style = {"box": None, "pad_edge": False} if plain else {"box": boxes.HEAVY_HEAD}

    findings = report["findings"]
    colour = {"error": "red", "warning": "yellow", "info": "blue"}
    if findings:
        by_code: dict[str, list[dict]] = {}
        for f in findings:
            by_code.setdefault(f["code"], []).append(f)
        table = Table(title="Findings by rule", title_justify="left", **style)
        for col in ("code", "severity", "findings", "episodes"):
            table.add_column(col)
        for code, fs in sorted(by_code.items()):
            sev = fs[0]["severity"]
            table.add_row(
                code, f"[{colour[sev]}]{sev}[/]", str(len(fs)), str(len({f["episode"] for f in fs if f["episode"]}))
            )
        console.print(table)
        detail = Table(title="Findings", title_justify="left", show_lines=False, **style)
        for col in ("code", "episode", "key", "frames", "message"):
            detail.add_column(col, overflow="fold", no_wrap=plain)
        for f in findings[:TABLE_ROWS]:
            frames = (
                ""
                if not f["frames"]
                else (str(f["frames"][0]) if f["frames"][0] == f["frames"][1] else f"{f['frames'][0]}-{f['frames'][1]}")
            )
            detail.add_row(
                f"[{colour[f['severity']]}]{f['code']}[/]",
                escape(f["episode"] or "(dataset)"),
                escape(f["key"] or ""),
                frames,
                escape(f["message"]),
            )
        console.print(detail)
        if len(findings) > TABLE_ROWS:
            console.print(f"... and {len(findings) - TABLE_ROWS} more findings (see --report-format json)")
    console.print(summary_line(report))


def render_text(
    report: dict[str, Any],
    fmt: str,
    fail_on: str = "error",
    files: dict[str, str] | None = None,
    root: str = ".",
    statistics: bool = False,
) -> str:
    """Every format as text; ``table`` as plain aligned columns (what a file or a pipe gets)."""
    if fmt == "lines":
        return render_lines(report, files, root, statistics)
    if fmt == "table":
        import io

        from rich.console import Console

        buffer = io.StringIO()
        render_table(report, Console(file=buffer, width=100_000, no_color=True, highlight=False), plain=True)
        return "".join(line.rstrip() + "\n" for line in buffer.getvalue().splitlines())
    if fmt == "json":
        return render_json(report)
    if fmt == "github":
        return render_github(report, files, root)
    if fmt == "junit":
        return render_junit(report, fail_on)
    raise ValueError(fmt)
