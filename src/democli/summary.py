"""What a version folder holds, from its manifest and reports alone (no episode is opened)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from democli.version import MANIFEST, read_manifest

TOP_CODES = 8


def summarize(version_dir: Path) -> dict[str, Any]:
    manifest = read_manifest(version_dir)
    reports = {}
    for rel in sorted(manifest["sidecars"]):
        if rel.startswith("reports/") and rel.endswith(".json"):
            reports[rel[len("reports/"):-len(".json")]] = json.loads((Path(version_dir) / rel).read_text("utf-8"))
    frames = sum(e["frames"] for e in manifest["episodes"])
    size = sum(e["bytes"] for e in manifest["episodes"])
    return {"path": str(version_dir), "name": manifest["name"], "stage": manifest["stage"],
            "contract": manifest["contract"], "episodes": len(manifest["episodes"]), "frames": frames,
            "bytes": size, "reports": reports}


def format_summary(s: dict[str, Any]) -> str:
    c = s["contract"]
    lines = [f"{s['path']}: version of '{s['name']}' made by `democli {s['stage']['command']}` "
             f"(democli {s['stage']['democli']})",
             f"  contract   {c['name']} {c['version']} (sha256 {c['sha256'][:12]}…)",
             f"  episodes   {s['episodes']} ({s['frames']} frames, {s['bytes'] / 1e6:.1f} MB)"]
    for stage, report in s["reports"].items():
        e = report["episodes"]
        lines.append(f"  {stage:<10} {e['checked']} checked: {e['with_errors']} with errors, "
                     f"{e['with_warnings']} with warnings")
        counts = sorted(report.get("counts", {}).items(), key=lambda kv: (-kv[1], kv[0]))
        for code, n in counts[:TOP_CODES]:
            example = next(f for f in report["findings"] if f["code"] == code)
            lines.append(f"    {code} x{n:<4} {example['severity']:<8} e.g. {example['message'][:90]}")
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
    lines = [f"democli run: {len(first['episodes'])} episodes in ({first['name']}), contract "
             f"{first['contract']['name']} {first['contract']['version']}"]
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
            line += f"   {e['with_errors']} with errors, {e['with_warnings']} with warnings"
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
                f", refused {len(refused)} ({', '.join(sorted({f['code'] for f in refused}))})" if refused else "")
        lines.append(line)
    lines.append(f"  lineage    democli log {final}")
    return "\n".join(lines)
