"""What a version folder holds, from its manifest and reports alone (no episode is opened)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from democli.report import counts_text
from democli.version import MANIFEST, read_manifest

TOP_CODES = 8
EXAMPLE_WIDTH = 90


def clip(text: str, width: int = EXAMPLE_WIDTH) -> str:
    """One line of at most ``width`` characters, an ellipsis where it was cut."""
    text = " ".join(str(text).split())
    return text if len(text) <= width else text[: width - 1].rstrip() + "…"


def summarize(version_dir: Path) -> dict[str, Any]:
    manifest = read_manifest(version_dir)
    reports = {}
    for rel in sorted(manifest["sidecars"]):
        if rel.startswith("reports/") and rel.endswith(".json"):
            reports[rel[len("reports/") : -len(".json")]] = json.loads((Path(version_dir) / rel).read_text("utf-8"))
    frames = sum(e["frames"] for e in manifest["episodes"])
    size = sum(e["bytes"] for e in manifest["episodes"])
    return {
        "path": str(version_dir),
        "name": manifest["name"],
        "stage": manifest["stage"],
        "contract": manifest["contract"],
        "episodes": len(manifest["episodes"]),
        "frames": frames,
        "bytes": size,
        "reports": reports,
        "facts": sidecar_facts(version_dir),
    }


def format_summary(s: dict[str, Any]) -> str:
    c = s["contract"]
    lines = [
        f"{s['path']}: version of '{s['name']}' made by `democli {s['stage']['command']}` "
        f"(democli {s['stage']['democli']})",
        f"  contract   {c['name']} {c['version']} (sha256 {c['sha256'][:12]}…)",
        f"  episodes   {s['episodes']} ({s['frames']} frames, {s['bytes'] / 1e6:.1f} MB)",
    ]
    lines += [f"  {name:<10} {text}" for name, text in _fact_rows(s["facts"])]
    for stage, report in s["reports"].items():
        e = report["episodes"]
        lines.append(f"  {stage:<10} {e['checked']} checked: {counts_text(e)}")
        counts = sorted(report.get("counts", {}).items(), key=lambda kv: (-kv[1], kv[0]))
        for code, n in counts[:TOP_CODES]:
            example = next(f for f in report["findings"] if f["code"] == code)
            lines.append(f"    {code} x{n:<4} {example['severity']:<8} e.g. {clip(example['message'])}")
        if len(counts) > TOP_CODES:
            lines.append(f"    ... {len(counts) - TOP_CODES} more rule codes (reports/{stage}.json)")
    lines.append(f"  files      {Path(s['path']) / MANIFEST}, {Path(s['path']) / 'reports'}/")
    return "\n".join(lines)


def run_summary(final: Path, exports: list[Path]) -> str:
    """What a whole run did, from the final version's lineage: episodes in, drops per stage with
    their top reasons, the split counts, the statistics, and where the exports and cards are."""
    from collections import Counter

    from democli.lineage import lineage

    steps = list(reversed(lineage(final)))
    first = steps[0].manifest
    lines = [
        f"democli run: {len(first['episodes'])} episodes in ({first['name']}), contract "
        f"{first['contract']['name']} {first['contract']['version']}"
    ]
    previous = len(first["episodes"])
    for step in steps:
        m = step.manifest
        n = len(m["episodes"])
        stage = m["stage"]["command"]
        removed = step.removed
        line = f"  {stage:<10} {step.path.name:<16} {n:>6} episodes"
        if removed:
            reasons = Counter(code for r in removed for code in (r.get("codes") or [r["reason"]]))
            top = ", ".join(f"{code} x{k}" for code, k in sorted(reasons.items(), key=lambda kv: (-kv[1], kv[0]))[:4])
            line += f"   dropped {len(removed)} ({top})"
        elif n < previous:
            line += f"   dropped {previous - n}"
        report = step.path / "reports" / f"{stage}.json"
        if stage == "validate" and report.is_file():
            e = json.loads(report.read_text("utf-8"))["episodes"]
            line += f"   {counts_text(e)}"
        lines.append(line)
        previous = n
    splits = Path(final) / "splits.json"
    if splits.is_file():
        counts = json.loads(splits.read_text("utf-8"))["counts"]
        lines.append("  splits     " + ", ".join(f"{k} {counts[k]}" for k in ("train", "val", "test") if k in counts))
    stats = Path(final) / "stats.json"
    if stats.is_file():
        lines.append(f"  stats      {stats} (train split only)")
    for export in exports:
        card = Path(export) / "README.md"
        line = f"  export     {export}" + (f"   card {card}" if card.is_file() else "")
        report = Path(export) / "reports" / "export.json"
        if report.is_file():
            data = json.loads(report.read_text("utf-8"))
            refused = [f for f in data["findings"] if f["episode"]]
            line += f"   {data['export']['episodes']} episodes" + (
                f", refused {len(refused)} ({', '.join(sorted({f['code'] for f in refused}))})" if refused else ""
            )
        lines.append(line)
    lines.append(f"  lineage    democli log {final}")
    return "\n".join(lines)


def operator_table(
    quality: dict[str, Any] | None,
    records: Sequence[dict[str, Any]] = (),
    min_success: float = 0.0,
    max_cv: float = float("inf"),
) -> dict[str, Any]:
    """A version's operator table, the one every command shows (info, report): the filter's, from
    the quality.json the version carries — the operators its Q201 findings name, judged over the
    episodes it scored, before it dropped any (dropping failures would make every success rate
    look better) — else ``operator_report`` over the version's episode records.
    ``{"source": "quality.json" | "episodes", "episodes": n judged, "rows": {op: row},
    "flagged": [op, ...]}``."""
    if quality is not None and isinstance(quality.get("operators"), dict):
        rows = quality["operators"]
        unknown = int(quality.get("unknown_operators") or 0)
        source = "quality.json"
    else:
        from democli.stages.filter import operator_report, prepare, unknown_operators

        prepared = prepare(list(records))
        rows = operator_report(prepared, min_success, max_cv)
        unknown = unknown_operators(prepared)
        source = "episodes"
    return {
        "source": source,
        "episodes": sum(int(r["episodes"]) for r in rows.values()) + unknown,
        "unknown": unknown,
        "rows": rows,
        "flagged": sorted(op for op, r in rows.items() if r.get("flags")),
    }


def operators_text(table: dict[str, Any]) -> str:
    """``op_2, op_4 flagged by filter over the 181 episodes it scored (quality.json)``."""
    who = ", ".join(table["flagged"]) or "none"
    if table["source"] == "quality.json":
        return (
            f"{who} flagged by filter over the {table['episodes']} episodes it scored, before its drops (quality.json)"
        )
    return f"{who} flagged over this version's {table['episodes']} episodes"


def sidecar_facts(version_dir: Path) -> dict[str, Any]:
    """What the version's sidecars say in a few numbers: split counts, statistics, kept/dropped."""
    root = Path(version_dir)
    manifest = read_manifest(root)
    sidecars = manifest.get("sidecars", {})
    out: dict[str, Any] = {}
    if "splits.json" in sidecars:
        out["splits"] = json.loads((root / "splits.json").read_text("utf-8")).get("counts", {})
    if "stats.json" in sidecars:
        stats = json.loads((root / "stats.json").read_text("utf-8"))
        out["stats"] = {
            "features": sorted(stats.get("features", {})),
            "episodes": stats.get("episodes"),
            "episode_count": stats.get("episode_count"),
        }
    if "quality.json" in sidecars:
        q = json.loads((root / "quality.json").read_text("utf-8"))
        out["quality"] = {
            "scored": len(q.get("episodes", {})),
            "under_filled": len(q.get("coverage", {}).get("under_filled", [])),
        }
        out["operators"] = operator_table(q)
    removed = root / "removed.json"
    if removed.is_file():
        out["removed"] = len(json.loads(removed.read_text("utf-8")).get("removed", []))
    return out


def _fact_rows(facts: dict[str, Any]) -> list[tuple[str, str]]:
    """The sidecars' facts as (name, text) rows, the same for the tables and the plain lines."""
    rows = []
    if "removed" in facts:
        rows.append(("removed", f"{facts['removed']} here (removed.json)"))
    if "splits" in facts:
        order = {"train": 0, "val": 1, "test": 2}  # as democli summary and the report list them
        splits = sorted(facts["splits"].items(), key=lambda kv: (order.get(kv[0], 3), kv[0]))
        rows.append(("splits", ", ".join(f"{k} {v}" for k, v in splits)))
    if "stats" in facts:
        st = facts["stats"]
        rows.append(
            (
                "statistics",
                f"{len(st['features'])} features over {st['episode_count']} {st['episodes']} episodes (stats.json)",
            )
        )
    if "quality" in facts:
        q = facts["quality"]
        rows.append(
            (
                "quality",
                f"{q['scored']} kept by filter with their scores (quality.json); "
                f"{q['under_filled']} coverage cells under-filled",
            )
        )
    if facts.get("operators"):
        rows.append(("operators", operators_text(facts["operators"])))
    return rows


def render_summary(s: dict[str, Any], console) -> None:
    """The summary as rich tables, for a terminal (democli info)."""
    from rich.markup import escape
    from rich.table import Table

    c = s["contract"]
    overview = Table(title=escape(str(s["path"])), show_header=False, title_justify="left")
    overview.add_column(style="bold")
    overview.add_column()
    overview.add_row("name", escape(str(s["name"])))
    overview.add_row("made by", f"democli {s['stage']['command']} (democli {s['stage']['democli']})")
    overview.add_row("contract", f"{c['name']} {c['version']} (sha256 {c['sha256'][:12]}…)")
    overview.add_row("episodes", f"{s['episodes']} ({s['frames']} frames, {s['bytes'] / 1e6:.1f} MB)")
    facts = s["facts"]
    for name, text in _fact_rows(facts):
        overview.add_row(name, escape(text))
    console.print(overview)
    for stage, report in s["reports"].items():
        e = report["episodes"]
        table = Table(title=f"reports/{stage}.json: {e['checked']} checked, {counts_text(e)}", title_justify="left")
        table.add_column("code", style="bold")
        table.add_column("count", justify="right")
        table.add_column("severity")
        table.add_column("example")
        counts = sorted(report.get("counts", {}).items(), key=lambda kv: (-kv[1], kv[0]))
        colour = {"error": "red", "warning": "yellow", "info": "dim"}
        for code, n in counts[:TOP_CODES]:
            example = next(f for f in report["findings"] if f["code"] == code)
            sev = example["severity"]
            table.add_row(code, str(n), f"[{colour.get(sev, 'default')}]{sev}[/]", escape(clip(example["message"])))
        if len(counts) > TOP_CODES:
            table.add_row("…", "", "", f"{len(counts) - TOP_CODES} more rule codes (reports/{stage}.json)")
        if counts:
            console.print(table)
        else:
            console.print(f"reports/{stage}.json: {e['checked']} checked, no findings")


EPISODE_COLUMNS = ("id", "frames", "duration_s", "task", "operator", "success", "split")


def episode_rows(version_dir: Path) -> list[dict[str, Any]]:
    """One row per episode of a version (``democli info --episodes``, ``show --list``): id and
    frames from the manifest, duration from its timestamps, task, operator and success from its
    metadata, split from splits.json. Each episode's metadata and clock are read; an episode
    that does not open still gets its row, with the unknown values None."""
    import json as _json

    from democli.contract import load_contract
    from democli.errors import DemocliError
    from democli.formats import open_input
    from democli.formats import open_episode

    root = Path(version_dir)
    manifest = read_manifest(root)
    frames = {e["id"]: e["frames"] for e in manifest["episodes"]}
    splits = {}
    if (root / "splits.json").is_file():
        splits = _json.loads((root / "splits.json").read_text("utf-8")).get("episodes", {})
    contract = load_contract(root / "contract.yaml") if (root / "contract.yaml").is_file() else None
    language = contract.metadata_language if contract is not None else None
    inp = open_input(root)
    rows = []
    for ref in sorted(inp.refs, key=lambda r: r.id):
        meta: dict[str, Any] = {}
        duration = None
        try:
            with open_episode(inp.root, ref, contract) as episode:
                value = _json.loads(episode.metadata_raw) if episode.metadata_raw else {}
                meta = value if isinstance(value, dict) else {}
                if "timestamps" in episode.arrays and episode.arrays["timestamps"].frames > 1:
                    t = episode.read("timestamps")
                    duration = round(float(t[-1] - t[0]), 3)
        except (DemocliError, OSError, ValueError, KeyError, RecursionError):
            pass
        task = meta.get(language) if language in meta else (language if language else meta.get("task_id"))
        rows.append(
            {
                "id": ref.id,
                "frames": frames.get(ref.id),
                "duration_s": duration,
                "task": task,
                "operator": meta.get("operator_id"),
                "success": meta.get("success"),
                "split": splits.get(ref.id),
            }
        )
    return rows


def format_rows(rows: list[dict[str, Any]], columns: tuple[str, ...] = EPISODE_COLUMNS) -> str:
    """Plain aligned columns, one row a line; unknown values as ``-``."""

    def cell(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, bool):
            return "true" if v else "false"
        return " ".join(str(v).split())

    table = [list(columns)] + [[cell(r.get(c)) for c in columns] for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(columns))]
    return "".join("  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip() + "\n" for row in table)


def nearest_ids(wanted: str, ids: list[str], n: int = 3) -> list[str]:
    """The ids closest to a mistyped or removed one: same prefix and nearest number first
    (episode_000012 -> episode_000011, episode_000013), else by spelling."""
    import difflib
    import re

    m = re.fullmatch(r"(.*?)(\d+)", wanted)
    if m:
        prefix, number = m.group(1), int(m.group(2))
        numbered = [
            (abs(int(mm.group(2)) - number), i)
            for i in ids
            if (mm := re.fullmatch(r"(.*?)(\d+)", i)) and mm.group(1) == prefix
        ]
        if numbered:
            return [i for _, i in sorted(numbered)[:n]]
    return difflib.get_close_matches(wanted, ids, n=n, cutoff=0.5)
