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
