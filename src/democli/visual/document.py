"""The document of ``democli report``: every figure's numbers as one JSON-able dict (schema
``REPORT_SCHEMA``, docs/reports.md), assembled from what the version holds (its manifest,
sidecars and the reports of its lineage) and what its episodes folded into. ``html`` draws it
as a page; ``render_json`` writes it for ``--report-format json``."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from democli import __version__
from democli.contract import Contract
from democli.errors import read_json
from democli.report import REPORT_SCHEMA
from democli.visual import accumulate as acc

WORST = 10  # episodes with the most findings that get a section of their own
SEVERITY_WEIGHT = {"error": 100, "warning": 10, "info": 1}
SPLITS = ("train", "val", "test")


@dataclass
class ReportParts:
    """What the document is assembled from: the version's own (``manifest``, ``lineage_rows``,
    ``reports`` and ``filter_removed`` from ``lineage_section``, ``findings`` from
    ``findings_section``, the ``present`` episode ids, the splits.json, quality.json and
    stats.json sidecars) and the episodes' folded partials (``records``, the histograms over
    all episodes and ``per_split``, ``ranges``, the workspace ``grid``, the worst episodes'
    ``traces``, the unreadable episodes' ``failures``)."""

    version: Path
    manifest: dict[str, Any]
    contract: Contract
    lineage_rows: list[dict[str, Any]]
    reports: list[dict[str, Any]]
    filter_removed: dict[str, Any] | None
    findings: dict[str, Any]
    present: set[str]
    splits_doc: dict[str, Any] | None
    quality: dict[str, Any] | None
    stats: dict[str, Any] | None
    records: list[dict[str, Any]] = field(default_factory=list)
    hists: dict[str, list[acc.Histogram]] = field(default_factory=dict)
    per_split: dict[str, dict[str, list[acc.Histogram]]] = field(default_factory=lambda: {s: {} for s in SPLITS})
    ranges: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    grid: acc.Occupancy = field(default_factory=acc.Occupancy)
    traces: dict[str, Any] = field(default_factory=dict)
    failures: list[dict[str, Any]] = field(default_factory=list)


def read_version_json(path: Path) -> Any:
    return read_json(path, hint="democli verify VERSION re-checks the version's files")


def _text(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, sort_keys=True)


def lineage_section(version: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, Any] | None]:
    """(the lineage, oldest first, with what each stage removed; every stage report; the filter's removals)."""
    from collections import Counter

    from democli.lineage import lineage

    steps = list(reversed(lineage(version)))
    rows, reports, filter_removed = [], [], None
    for step in steps:
        m = step.manifest
        stage = m["stage"]["command"]
        removed = step.removed
        reasons = Counter(code for r in removed for code in (r.get("codes") or [r["reason"]]))
        rows.append(
            {
                "version": step.path.name,
                "stage": stage,
                "episodes": len(m["episodes"]),
                "options": m["stage"]["options"],
                "removed": len(removed),
                "reasons": dict(sorted(reasons.items())),
                "removed_episodes": [
                    {
                        "episode": r["episode"],
                        "reason": r["reason"],
                        "codes": r.get("codes") or [],
                        "message": r.get("message", ""),
                        "kept": r.get("kept"),
                    }
                    for r in removed
                ],
            }
        )
        for rel in sorted(m.get("sidecars", {})):
            if rel.startswith("reports/") and rel.endswith(".json") and (step.path / rel).is_file():
                reports.append(
                    {
                        "version": step.path.name,
                        "stage": rel[len("reports/") : -len(".json")],
                        "report": read_version_json(step.path / rel),
                    }
                )
        if stage == "filter":
            filter_removed = {"version": step.path.name, "removed": removed}
    return rows, reports, filter_removed


def findings_section(reports: list[dict[str, Any]], present: set[str]) -> dict[str, Any]:
    from democli.checks import REGISTRY

    by_code: dict[str, dict[str, Any]] = {}
    stages = []
    unique: dict[tuple[Any, ...], dict[str, Any]] = {}
    for entry in reports:
        r = entry["report"]
        label = f"{entry['stage']} ({entry['version']})"
        stages.append(
            {
                "stage": entry["stage"],
                "version": entry["version"],
                "label": label,
                "episodes": r.get("episodes"),
                "counts": dict(r.get("counts", {})),
            }
        )
        for f in r.get("findings", []):
            row = by_code.setdefault(
                f["code"],
                {
                    "code": f["code"],
                    "name": getattr(REGISTRY.get(f["code"]), "name", ""),
                    "severity": f["severity"],
                    "counts": {},
                    "episodes": set(),
                },
            )
            row["counts"][label] = row["counts"].get(label, 0) + 1
            if f.get("episode"):
                row["episodes"].add(f["episode"])
            key = (
                f["code"],
                f.get("episode"),
                f.get("key"),
                tuple(f["frames"]) if f.get("frames") else None,
                f["message"],
            )
            unique.setdefault(key, f)  # a later stage repeating an earlier one's finding counts once
    per_episode: dict[str, dict[str, Any]] = {}
    for f in unique.values():
        eid = f.get("episode")
        if not eid:
            continue
        e = per_episode.setdefault(
            eid, {"episode": eid, "error": 0, "warning": 0, "info": 0, "codes": set(), "findings": []}
        )
        e[f["severity"]] = e.get(f["severity"], 0) + 1
        e["codes"].add(f["code"])
        e["findings"].append(f)
    ranked = sorted(
        per_episode.values(), key=lambda e: (-sum(SEVERITY_WEIGHT[s] * e[s] for s in SEVERITY_WEIGHT), e["episode"])
    )
    worst: list[dict[str, Any]] = []
    for e in ranked:
        if e["episode"] in present and len(worst) < WORST:
            worst.append(
                {
                    "episode": e["episode"],
                    "errors": e["error"],
                    "warnings": e["warning"],
                    "infos": e["info"],
                    "codes": sorted(e["codes"]),
                    "findings": sorted(e["findings"], key=lambda f: (f["frames"] or [-1])[0]),
                }
            )
    by_severity: dict[str, int] = {}
    for f in unique.values():
        by_severity[f["severity"]] = by_severity.get(f["severity"], 0) + 1
    codes = [{**row, "episodes": len(row["episodes"])} for _c, row in sorted(by_code.items())]
    return {"stages": stages, "by_code": codes, "by_severity": dict(sorted(by_severity.items())), "worst": worst}


def drop_command(version: Path, ids: list[str]) -> str | None:
    """The shell command that drops ``ids`` from ``version`` into a sibling version: the ids go to a
    file of one id a line (what ``filter --drop-ids`` reads), then filter runs on it; None without ids."""
    import shlex

    if not ids:
        return None
    out = version.parent / f"{version.absolute().name}-pruned"
    listed = " ".join(shlex.quote(i) for i in ids)
    return (
        f"printf '%s\\n' {listed} > worst-episodes.txt && democli filter {shlex.quote(version.as_posix())} "
        f"-o {shlex.quote(out.as_posix())} --drop-ids worst-episodes.txt"
    )


def histogram_section(
    contract: Contract, hists: dict[str, list[acc.Histogram]], ranges: dict[str, dict[str, np.ndarray]]
) -> dict[str, Any]:
    out = {}
    for path in sorted(hists):
        spec = contract.keys.get(path)
        dims = []
        for d, h in enumerate(hists[path]):
            edges, counts = h.display()
            row: dict[str, Any] = {
                "dim": d,
                "name": spec.names[d] if spec and spec.names and d < len(spec.names) else None,
                "edges": edges,
                "counts": counts,
                "total": h.total,
                "nonfinite": h.nonfinite,
                "min": h.min if h.total else None,
                "max": h.max if h.total else None,
                "saturated": False,
                "bimodal": bool(spec is not None and spec.kind == "continuous" and acc.is_bimodal(counts)),
            }
            if path in ranges:
                r = ranges[path]
                share = float(r["at_bound"][d]) / h.total if h.total else 0.0
                clipped = int(r["saturated_episodes"][d])
                row.update(
                    {
                        "below": int(r["below"][d]),
                        "above": int(r["above"][d]),
                        "at_bound": int(r["at_bound"][d]),
                        "at_bound_share": share,
                        "saturated_episodes": clipped,
                        # the dataset's call, by the contract's saturation_fraction over all its
                        # frames; the episodes clipped past it (V103's call) are counted apart
                        "saturated": bool(
                            spec is not None and spec.kind == "continuous" and share > contract.saturation_fraction
                        ),
                    }
                )
            dims.append(row)
        out[path] = {
            "units": spec.units if spec else None,
            "kind": spec.kind if spec else None,
            "range": list(spec.range) if spec and spec.range else None,
            "dims": dims,
            "group": path.split("/", 1)[0],
        }
    return out


def quality_section(
    quality: dict[str, Any] | None, filter_removed: dict[str, Any] | None, present: set[str]
) -> dict[str, Any] | None:
    if quality is None:
        return None
    kept = {eid: q for eid, q in quality.get("episodes", {}).items() if eid in present}
    removed = [r for r in (filter_removed or {}).get("removed", []) if r.get("reason") == "score"]
    variants: dict[str, dict[str, list[Any]]] = {}
    for _eid, q in sorted(kept.items()):
        if q.get("score") is not None:
            variants.setdefault(_text(q.get("variant")), {"kept": [], "removed": []})["kept"].append(q["score"])
    for r in removed:
        v = _text((r.get("metrics") or {}).get("variant"))
        if r.get("score") is not None:
            variants.setdefault(v, {"kept": [], "removed": []})["removed"].append(r["score"])
    out = {}
    for v, d in sorted(variants.items()):
        cut = None
        if d["removed"] and d["kept"]:
            cut = (max(d["removed"]) + min(d["kept"])) / 2  # any line between the two keeps the same episodes
        out[v] = {"kept": sorted(d["kept"]), "removed": sorted(d["removed"]), "cut": cut}
    labels: dict[str, int] = {}
    for q in kept.values():
        labels[q.get("label", "ranked")] = labels.get(q.get("label", "ranked"), 0) + 1
    return {
        "drop_bottom": quality.get("drop_bottom"),
        "weights": quality.get("weights"),
        "variants": out,
        "labels": dict(sorted(labels.items())),
        "scores": {eid: kept[eid].get("score") for eid in sorted(kept)},
    }


def _count(values: Iterable[Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        out[_text(v)] = out.get(_text(v), 0) + 1
    return dict(sorted(out.items()))


def build_document(parts: ReportParts) -> dict[str, Any]:
    """The report's document (schema REPORT_SCHEMA, docs/reports.md) from its parts."""
    from democli.stages.filter import coverage_report
    from democli.summary import operator_table

    version, c, findings = parts.version, parts.contract, parts.findings
    frames = sum(e["frames"] for e in parts.manifest["episodes"])
    seconds = 0.0
    for r in parts.records:
        d = r["metrics"].get("duration_s")
        seconds += d if d is not None else r["frames"] / c.control_hz
    md = [r["metadata"] or {} for r in parts.records]
    # the one operator table info shows too: the filter's (quality.json) when the version has one
    operators = operator_table(parts.quality, parts.records, c.min_operator_success, c.max_duration_variance)
    coverage = coverage_report(parts.records, c.coverage_axes, c.metadata_allowed, c.min_per_cell)
    emd_rows: dict[str, dict[str, list[Any]]] = {}
    for path in sorted(parts.hists):
        train = parts.per_split["train"].get(path)
        if not train:
            continue
        for other in ("val", "test"):
            hs = parts.per_split[other].get(path)
            if hs:
                emd_rows.setdefault(path, {})[other] = [acc.emd(a, b) for a, b in zip(train, hs)]
    split_report = next((r["report"].get("split") for r in reversed(parts.reports) if r["stage"] == "split"), None)
    probe_report = next((r["report"] for r in reversed(parts.reports) if r["stage"] == "probe"), None)
    workspace = None
    if c.positions:
        workspace = {
            "keys": [str(p) for p in c.positions],
            "cell_m": parts.grid.cell,
            "frames": parts.grid.total,
            "display_cell_m": parts.grid.cell * parts.grid.factor() if parts.grid.cells else None,
            "occupied_cells": len(parts.grid.cells),
            "projections": parts.grid.projections(),
        }
    worst: list[dict[str, Any]] = []
    by_id = {r["id"]: r for r in parts.records}
    for w in findings["worst"]:
        rec = by_id.get(w["episode"])
        worst.append(
            {
                **w,
                "metadata": rec["metadata"] if rec else None,
                "metrics": rec["metrics"] if rec else None,
                "trace": parts.traces.get(w["episode"]),
            }
        )
    findings = {**findings, "worst": worst, "drop_command": drop_command(Path(version), [w["episode"] for w in worst])}
    return {
        "schema": REPORT_SCHEMA,
        "democli": __version__,
        "version": {
            "name": parts.manifest["name"],
            "folder": Path(version).name,
            "path": Path(version).as_posix(),
            "stage": parts.manifest["stage"]["command"],
        },
        "contract": c.info(),
        "summary": {
            "episodes": len(parts.manifest["episodes"]),
            "frames": frames,
            "hours": seconds / 3600.0,
            "control_hz": c.control_hz,
            "by_task": _count(m.get("task_id") for m in md),
            "by_variant": _count(m.get("task_variant") for m in md),
            "by_operator": _count(m.get("operator_id") for m in md if m.get("operator_id") is not None),
            "operator_unknown": sum(1 for m in md if m.get("operator_id") is None),
            "by_split": dict(sorted(parts.splits_doc["counts"].items())) if parts.splits_doc else None,
            "lineage": parts.lineage_rows,
            "unreadable": parts.failures,
        },
        "findings": findings,
        "histograms": histogram_section(c, parts.hists, parts.ranges),
        "workspace": workspace,
        "coverage": coverage,
        "operators": {
            "min_success": c.min_operator_success,
            "max_duration_cv": c.max_duration_variance,
            **operators,
        },
        "quality": quality_section(parts.quality, parts.filter_removed, parts.present),
        "splits": None
        if parts.splits_doc is None
        else {
            "counts": dict(sorted(parts.splits_doc["counts"].items())),
            "emd": emd_rows,
            "recorded": split_report.get("action_distance") if split_report else None,
        },
        "normalization": None
        if parts.stats is None
        else {
            "episodes": parts.stats.get("episodes"),
            "episode_count": parts.stats.get("episode_count"),
            "features": parts.stats.get("features", {}),
        },
        "probe": probe_section(probe_report),
    }


def probe_section(report: dict[str, Any] | None) -> dict[str, Any] | None:
    """What ``democli probe`` found on this version or an ancestor (reports/probe.json), or None."""
    if not report or not isinstance(report.get("probe"), dict):
        return None
    p = report["probe"]
    alignment = p.get("alignment") or {}
    return {
        "verdict": p.get("verdict"),
        "val_loss": (p.get("val_loss") or [None])[-1],
        "baseline_val_loss": p.get("baseline_val_loss"),
        "epochs": len(p.get("val_loss") or []),
        "r2": p.get("r2") or {},
        "best_shift": alignment.get("best_shift"),
        "shift_judged": alignment.get("judged"),
        "findings": [
            {"code": f["code"], "key": f.get("key"), "message": f["message"]} for f in report.get("findings", [])
        ],
    }


def _finite(value: Any) -> Any:
    """NaN and infinity are not JSON: a metric that could not be computed is null."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def render_json(document: dict[str, Any]) -> str:
    """The figures' numbers as canonical JSON (the worst episodes' plot traces left out)."""
    slim = {
        **document,
        "findings": {
            **document["findings"],
            "worst": [{k: v for k, v in w.items() if k != "trace"} for w in document["findings"]["worst"]],
        },
    }
    return json.dumps(_finite(slim), sort_keys=True, indent=2, ensure_ascii=False, allow_nan=False) + "\n"
