"""The report as one self-contained HTML page: styles inline, figures as data: URIs, no script,
no request to anything outside the file."""

from __future__ import annotations

import base64
import json
import re
import secrets
import shlex
from html import escape
from typing import Any

from democli.visual import figures

STYLE = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:0;color:#222;background:#fafafa}
header{background:#1f3a5f;color:#fff;padding:14px 24px}
header h1{margin:0;font-size:22px} header p{margin:4px 0 0;font-size:13px;opacity:.85}
nav{background:#e8edf3;padding:8px 24px;font-size:13px;position:sticky;top:0}
nav a{margin-right:14px;color:#1f3a5f;text-decoration:none}
main{padding:8px 24px 40px;max-width:1100px}
section{background:#fff;border:1px solid #dde3ea;border-radius:6px;padding:12px 18px;margin:16px 0}
h2{font-size:18px;margin:4px 0 10px;color:#1f3a5f} h3{font-size:15px;margin:14px 0 6px}
table{border-collapse:collapse;font-size:12px;margin:6px 0 10px}
th,td{border:1px solid #dde3ea;padding:3px 7px;text-align:left;vertical-align:top}
th{background:#f0f3f7} td.n{text-align:right;font-variant-numeric:tabular-nums}
.error{color:#b03a2e;font-weight:600} .warning{color:#b9770e;font-weight:600} .info{color:#566573}
.flag{background:#fdedec} .low{background:#fdedec;color:#b03a2e;font-weight:600}
.cards{display:flex;flex-wrap:wrap;gap:10px} .card{background:#f0f3f7;border-radius:6px;padding:8px 14px}
.card b{display:block;font-size:20px} img{max-width:100%;height:auto;display:block;margin:6px 0}
.muted{color:#707b7c;font-size:12px}
"""


class _Figures:
    """The page's figures, asked for while the text is written and drawn afterwards, all at once:
    ``img`` records a figure (a ``figures`` function's name and arguments) and returns a marker
    for its place; ``fill`` draws them with ``figures.draw_all`` (on the run's workers, the
    results in the order asked) and puts each PNG in its place, so the page has the same bytes
    whatever the number of workers."""

    def __init__(self) -> None:
        self.jobs: list[tuple[str, tuple[Any, ...]]] = []
        self.alts: list[str] = []
        self.mark = f"\x00figure-{secrets.token_hex(8)}-"  # no text of the page can hold it

    def img(self, alt: str, name: str, *args: Any) -> str:
        self.jobs.append((name, args))
        self.alts.append(alt)
        return f"{self.mark}{len(self.jobs) - 1}\x00"

    def fill(self, text: str, run: Any) -> str:
        pngs = figures.draw_all(self.jobs, run)
        return re.sub(
            re.escape(self.mark) + "([0-9]+)\x00", lambda m: _img(pngs[int(m[1])], self.alts[int(m[1])]), text
        )


def _img(data: bytes | None, alt: str) -> str:
    if not data:
        return ""
    return f'<img alt="{escape(alt)}" src="data:image/png;base64,{base64.b64encode(data).decode("ascii")}">'


def _num(x: Any, digits: int = 4) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return escape(str(x))


def _table(head: list[str], rows: list[list[str]], numeric: set[int] | None = None) -> str:
    numeric = numeric or set()
    out = ["<table><tr>" + "".join(f"<th>{escape(h)}</th>" for h in head) + "</tr>"]
    for row in rows:
        cls = ""
        if row and isinstance(row[0], tuple):  # (row class, first cell)
            cls, first = row[0]
            row = [first] + row[1:]
        out.append(
            f'<tr class="{cls}">'
            + "".join(f'<td class="n">{c}</td>' if i in numeric else f"<td>{c}</td>" for i, c in enumerate(row))
            + "</tr>"
        )
    out.append("</table>")
    return "".join(out)


def anchor(episode: str) -> str:
    return "episode-" + "".join(ch if ch.isalnum() or ch in "-_" else "-" for ch in episode)


def _counts_table(title: str, counts: dict[str, int] | None) -> str:
    if not counts:
        return ""
    return f"<h3>{escape(title)}</h3>" + _table(
        ["value", "episodes"], [[escape(k), str(v)] for k, v in counts.items()], {1}
    )


def _summary(doc: dict[str, Any]) -> str:
    s = doc["summary"]
    cards = [
        ("episodes", s["episodes"]),
        ("frames", s["frames"]),
        ("hours", f"{s['hours']:.2f}"),
        ("control rate", f"{s['control_hz']:g} Hz"),
    ]
    if s.get("by_split"):
        cards.append(("train / val / test", " / ".join(str(s["by_split"].get(k, 0)) for k in ("train", "val", "test"))))
    parts = ['<section id="summary"><h2>Summary</h2><div class="cards">']
    parts += [f'<div class="card"><b>{escape(str(v))}</b>{escape(k)}</div>' for k, v in cards]
    parts.append("</div>")
    parts.append('<div class="cards">')
    for title, key in (("per task", "by_task"), ("per task variant", "by_variant"), ("per operator", "by_operator")):
        parts.append(f"<div>{_counts_table(title, s.get(key))}</div>")
    parts.append("</div>")
    if s.get("unreadable"):
        parts.append(
            "<h3>Episodes that could not be read</h3>"
            + _table(["episode", "why"], [[escape(u["episode"]), escape(u["message"])] for u in s["unreadable"]])
        )
    rows = []
    for step in s["lineage"]:
        why = ", ".join(f"{escape(k)} ×{v}" for k, v in step["reasons"].items())
        rows.append(
            [escape(step["version"]), escape(step["stage"]), str(step["episodes"]), str(step["removed"]), why or "–"]
        )
    parts.append("<h3>Lineage: what each stage removed and why</h3>")
    parts.append(_table(["version", "stage", "episodes", "removed", "reasons"], rows, {2, 3}))
    removed = [(step, r) for step in s["lineage"] for r in step["removed_episodes"]]
    if removed:
        parts.append(
            "<details><summary>every removed episode</summary>"
            + _table(
                ["stage", "episode", "reason", "codes", "message"],
                [
                    [
                        escape(st["stage"]),
                        escape(r["episode"]),
                        escape(r["reason"]),
                        escape(", ".join(r["codes"])),
                        escape(r["message"][:160]) + (f" (kept twin {escape(r['kept'])})" if r.get("kept") else ""),
                    ]
                    for st, r in removed
                ],
            )
            + "</details>"
        )
    parts.append("</section>")
    return "".join(parts)


def _findings(doc: dict[str, Any]) -> str:
    f = doc["findings"]
    labels = [s["label"] for s in f["stages"]]
    parts = ['<section id="findings"><h2>Findings by rule code</h2>']
    sev = ", ".join(f'<span class="{escape(k)}">{v} {escape(k)}</span>' for k, v in f["by_severity"].items())
    parts.append(f"<p>Distinct findings across the lineage: {sev or 'none'}.</p>")
    if f["by_code"]:
        rows = [
            [
                f"<b>{escape(r['code'])}</b>",
                escape(r["name"]),
                f'<span class="{escape(r["severity"])}">{escape(r["severity"])}</span>',
                str(r["episodes"] or "–"),
            ]
            + [str(r["counts"].get(lab, "")) for lab in labels]
            for r in f["by_code"]
        ]
        parts.append(_table(["code", "rule", "severity", "episodes"] + labels, rows, set(range(3, 4 + len(labels)))))
    if f["worst"]:
        parts.append("<h3>Worst episodes still in this version</h3>")
        rows = [
            [
                f'<a href="#{anchor(w["episode"])}">{escape(w["episode"])}</a>',
                str(w["errors"]),
                str(w["warnings"]),
                str(w["infos"]),
                escape(", ".join(w["codes"])),
            ]
            for w in f["worst"]
        ]
        parts.append(_table(["episode", "errors", "warnings", "info", "codes"], rows, {1, 2, 3}))
        if f.get("drop_command"):
            parts.append(
                '<p class="muted">Drop these episodes into a new version (copy into a shell):</p>'
                f"<pre><code>{escape(f['drop_command'])}</code></pre>"
            )
    parts.append("</section>")
    return "".join(parts)


def _histograms(doc: dict[str, Any], figs: _Figures, group: str, title: str, section: str) -> str:
    entries = {p: e for p, e in doc["histograms"].items() if e["group"] == group}
    if not entries:
        return ""
    parts = [
        f'<section id="{section}"><h2>{escape(title)}</h2>',
        '<p class="muted">Frame counts per dimension; dashed red lines are the contract\'s range. '
        'A dimension is <span class="error">saturated</span> when more than the contract\'s '
        "saturation_fraction of all its frames sit at a bound; the episodes where more than that share of "
        'their own frames do (rule V103) are counted apart. <span class="warning">Bimodal</span> '
        "when two separated modes each hold over 10% of the frames.</p>",
    ]
    flagged = []
    for path, e in entries.items():
        parts.append(figs.img(f"histograms of {path}", "histogram", path, e))
        for d in e["dims"]:
            if d.get("saturated") or d.get("bimodal") or d.get("below") or d.get("above") or d.get("nonfinite"):
                flagged.append(
                    [
                        escape(f"{path}[{d['dim']}]"),
                        _num(d.get("at_bound_share")),
                        _num(d.get("saturated_episodes")),
                        _num(d.get("below")),
                        _num(d.get("above")),
                        _num(d["nonfinite"]),
                        _num(d.get("saturated")),
                        _num(d.get("bimodal")),
                    ]
                )
    if flagged:
        parts.append(
            "<h3>Dimensions called out</h3>"
            + _table(
                [
                    "dimension",
                    "share of frames at a bound",
                    "episodes clipped",
                    "frames below range",
                    "frames above range",
                    "non-finite",
                    "saturated",
                    "bimodal",
                ],
                flagged,
                {1, 2, 3, 4, 5},
            )
        )
    parts.append("</section>")
    return "".join(parts)


def _workspace(doc: dict[str, Any], figs: _Figures) -> str:
    ws = doc.get("workspace")
    if not ws or not ws["projections"]:
        return ""
    return (
        '<section id="workspace"><h2>Workspace coverage</h2>'
        f'<p class="muted">End-effector positions binned in a 3-D grid of {ws["cell_m"] * 100:g} cm cells '
        f"({ws['occupied_cells']} cells visited, {ws['frames']} frames), projected onto three planes in "
        f"{ws['display_cell_m'] * 100:g} cm cells. "
        "Crosses mark sparse cells: visited, but with under 5% of the frames of a busy (90th-percentile) "
        "cell.</p>" + figs.img("workspace coverage heatmaps", "workspace", ws) + "</section>"
    )


def _coverage(doc: dict[str, Any], figs: _Figures) -> str:
    cov = doc["coverage"]
    if not cov["axes"]:
        return (
            '<section id="coverage"><h2>Coverage tracker</h2><p>The contract declares no coverage.axes.</p></section>'
        )
    parts = [
        '<section id="coverage"><h2>Coverage tracker</h2>',
        f"<p>Every combination of {escape(', '.join(cov['axes']))}; cells under min_per_cell = "
        f"{cov['min_per_cell']} are the next collection quota ({len(cov['under_filled'])} of "
        f"{len(cov['cells'])} cells).</p>",
        figs.img("coverage tracker heatmap", "coverage", cov),
    ]
    if cov["under_filled"]:
        rows = [
            [escape(", ".join(f"{k}={v}" for k, v in c["cell"].items())), str(c["episodes"]), str(c["needed"])]
            for c in cov["under_filled"]
        ]
        need = sum(c["needed"] for c in cov["under_filled"])
        parts.append(
            f"<details><summary>Collection quota: {need} more episodes over {len(rows)} cells</summary>"
            + _table(["cell", "episodes", "needed"], rows, {1, 2})
            + "</details>"
        )
    parts.append("</section>")
    return "".join(parts)


def _operators(doc: dict[str, Any]) -> str:
    o = doc["operators"]
    rows = []
    for op, r in o["rows"].items():
        cells = [
            escape(op),
            str(r["episodes"]),
            _num(r["success_rate"], 3),
            _num(r["mean_duration_s"], 3),
            _num(r["duration_cv"], 3),
            _num(r["smoothness"], 3),
            escape("; ".join(r["flags"])) or "–",
        ]
        rows.append([("flag" if r["flags"] else "", cells[0])] + cells[1:])
    return (
        '<section id="operators"><h2>Operators</h2>'
        f'<p class="muted">Flagged (Q201): success rate under {o["min_success"]:.0%} or a coefficient of '
        f"variation of durations over {o['max_duration_cv']:g}. Smoothness is 1 / (1 + mean jerk in m/s³).</p>"
        + _table(
            ["operator", "episodes", "success rate", "mean duration (s)", "duration CV", "smoothness", "flags"],
            rows,
            {1, 2, 3, 4, 5},
        )
        + "</section>"
    )


def _quality(doc: dict[str, Any], figs: _Figures) -> str:
    q = doc.get("quality")
    if not q:
        return (
            '<section id="quality"><h2>Quality scores</h2><p>No quality.json in this version: '
            "run democli filter.</p></section>"
        )
    rows = [[escape(v), str(len(d["kept"])), str(len(d["removed"])), _num(d["cut"])] for v, d in q["variants"].items()]
    return (
        '<section id="quality"><h2>Quality scores</h2>'
        '<p class="muted">The filter\'s composite score per episode (docs/filter.md); the dashed line is its '
        "cut between the highest dropped and the lowest kept score of each task variant.</p>"
        + figs.img("quality score distribution", "quality", q)
        + _table(["task variant", "kept", "dropped by score", "cut"], rows, {1, 2, 3})
        + "</section>"
    )


def _splits(doc: dict[str, Any], figs: _Figures) -> str:
    sp = doc.get("splits")
    if not sp:
        return '<section id="splits"><h2>Splits</h2><p>No splits.json in this version: run democli split.</p></section>'
    units = {p: e.get("units") for p, e in doc["histograms"].items()}
    rows = []
    for key, per in sorted(sp["emd"].items()):
        for split, values in sorted(per.items()):
            rows.append([escape(key), escape(split)] + [_num(v, 3) for v in values])
    width = max((len(r) for r in rows), default=2) - 2
    rows = [r + [""] * (width + 2 - len(r)) for r in rows]
    return (
        '<section id="splits"><h2>Split comparison</h2>'
        f"<p>{', '.join(f'{escape(k)} {v}' for k, v in sp['counts'].items())}. Earth mover's distance of each "
        "split's per-dimension distribution to train's, in the key's units (0: identical).</p>"
        + figs.img("split comparison", "split_distance", sp["emd"], units)
        + _table(["key", "split"] + [f"[{d}]" for d in range(width)], rows, set(range(2, width + 2)))
        + "</section>"
    )


def _flat(values: Any) -> list:
    """Per-channel image statistics come nested ([[r]], [[g]], ...); a table cell holds one number."""
    out: list = []
    for v in values if isinstance(values, list) else [values]:
        out.extend(_flat(v) if isinstance(v, list) else [v])
    return out


STAT_ROWS = ("count", "mean", "std", "min", "q01", "q50", "q99", "max")


def _normalization(doc: dict[str, Any]) -> str:
    n = doc.get("normalization")
    if not n:
        return (
            '<section id="normalization"><h2>Normalisation statistics</h2><p>No stats.json in this version: '
            "run democli normalize.</p></section>"
        )
    parts = [
        '<section id="normalization"><h2>Normalisation statistics</h2>',
        f"<p>From stats.json: over the {escape(str(n['episodes']))} split, {n['episode_count']} episodes.</p>",
    ]
    for path, f in sorted(n["features"].items()):
        dims = len(_flat(f.get("mean", [])))
        rows = [[escape(stat)] + [_num(v) for v in _flat(f.get(stat, []))] for stat in STAT_ROWS if stat in f]
        parts.append(f'<h3>{escape(path)} <span class="muted">({escape(str(f.get("policy")))})</span></h3>')
        parts.append(_table(["statistic"] + [f"[{d}]" for d in range(dims)], rows, set(range(1, dims + 1))))
    parts.append("</section>")
    return "".join(parts)


def _probe(doc: dict[str, Any]) -> str:
    p = doc.get("probe")
    if not p:
        return ""
    shift = p["best_shift"]
    judged = "" if p["shift_judged"] else " (absolute actions: reported, not judged)"
    rows = [[escape(name), _num(r2, 3)] for name, r2 in sorted(p["r2"].items())]
    found = "".join(f"<li>{escape(f['code'])} {escape(f['message'])}</li>" for f in p["findings"])
    return (
        '<section id="probe"><h2>Behaviour-cloning probe</h2>'
        f"<p>Verdict <b>{escape(str(p['verdict']))}</b> after {p['epochs']} epochs: val loss "
        f"{_num(p['val_loss'])} against {_num(p['baseline_val_loss'])} for the mean action; best action "
        f"shift {escape(str(shift))} frames{escape(judged)} (docs/probe.md).</p>"
        + (f"<ul>{found}</ul>" if found else "<p>No probe finding.</p>")
        + _table(["action dimension", "R²"], rows, {1})
        + "</section>"
    )


def _episodes(doc: dict[str, Any], figs: _Figures) -> str:
    worst = doc["findings"]["worst"]
    if not worst:
        return ""
    units = {p: e.get("units") for p, e in doc["histograms"].items()}
    version = doc["version"].get("path") or doc["version"]["folder"]
    parts = ['<section id="episodes"><h2>Worst episodes</h2>']
    for w in worst:
        md = w.get("metadata") or {}
        parts.append(f'<h3 id="{anchor(w["episode"])}">{escape(w["episode"])}</h3>')
        facts = ", ".join(
            f"{escape(k)}: {escape(json.dumps(md[k]) if not isinstance(md[k], str) else md[k])}"
            for k in ("task_variant", "operator_id", "session_id", "object_id", "success")
            if k in md
        )
        parts.append(
            f'<p class="muted">{facts}. Look closer: <code>democli show {escape(shlex.quote(version))} {escape(w["episode"])} '
            f"-o {escape(w['episode'])}.png</code></p>"
        )
        parts.append(figs.img(f"actions of {w['episode']}", "episode_trace", w, units))
        parts.append(figs.img(f"cameras of {w['episode']}", "camera_strip", w))
        rows = [
            [
                escape(f["code"]),
                f'<span class="{escape(f["severity"])}">{escape(f["severity"])}</span>',
                escape(f.get("key") or ""),
                escape("-".join(map(str, f["frames"])) if f.get("frames") else ""),
                escape(f["message"]),
            ]
            for f in w["findings"]
        ]
        parts.append(_table(["code", "severity", "key", "frames", "message"], rows))
    parts.append("</section>")
    return "".join(parts)


SECTIONS = (
    ("summary", "Summary"),
    ("findings", "Findings"),
    ("actions", "Actions"),
    ("states", "States"),
    ("workspace", "Workspace"),
    ("coverage", "Coverage"),
    ("operators", "Operators"),
    ("quality", "Quality"),
    ("splits", "Splits"),
    ("normalization", "Normalisation"),
    ("probe", "Probe"),
    ("episodes", "Worst episodes"),
)


def render_html(doc: dict[str, Any], run: Any = None) -> str:
    """The page of ``doc``; its figures are drawn on ``run``'s workers (a ``RunOptions``: workers,
    executor, ray_address, limits), in this process when it is None or has fewer than two."""
    figs = _Figures()
    body = [
        _summary(doc),
        _findings(doc),
        _histograms(doc, figs, "actions", "Action histograms", "actions"),
        _histograms(doc, figs, "observations", "Proprioceptive state histograms", "states"),
        _workspace(doc, figs),
        _coverage(doc, figs),
        _operators(doc),
        _quality(doc, figs),
        _splits(doc, figs),
        _normalization(doc),
        _probe(doc),
        _episodes(doc, figs),
    ]
    present = {s for s, _t in SECTIONS if f'id="{s}"' in "".join(body)}
    nav = "".join(f'<a href="#{s}">{escape(t)}</a>' for s, t in SECTIONS if s in present)
    v, c = doc["version"], doc["contract"]
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>democli report: {escape(v['name'])} ({escape(v['folder'])})</title>"
        f"<style>{STYLE}</style></head><body>"
        f"<header><h1>{escape(v['name'])} — {escape(v['folder'])}</h1>"
        f"<p>made by democli {escape(v['stage'])}; contract {escape(c['name'])} {escape(c['version'])} "
        f"(sha256 {escape(c['sha256'][:12])}); report by democli {escape(doc['democli'])}</p></header>"
        f"<nav>{nav}</nav><main>{figs.fill(''.join(body), run)}</main></body></html>\n"
    )
