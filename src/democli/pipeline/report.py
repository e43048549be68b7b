"""report and show: what a version holds, as numbers (JSON), figures and one HTML page.

The report streams: each episode becomes a small partial in a worker (dyadic histogram
counts per dimension, occupied workspace cells, its metrics and metadata), and the driver
folds them in episode-id order. Nothing is written into the version. docs/report.md.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from democli import __version__
from democli.checks.view import EpisodeView
from democli.contract import Contract
from democli.errors import OutputExistsError, UsageError, read_json
from democli.formats import open_episode, open_input
from democli.formats.episode import EpisodeRef
from democli.pipeline import RunOptions, check_output, failed, resolve_contract, run_map_ordered
from democli.report import REPORT_SCHEMA
from democli.version import atomic_file, write_file_atomically
from democli.visual import accumulate as acc
from democli.annotations.sidecar import read as read_annotation

WORST = 10  # episodes with the most findings that get a section of their own
TRACE_POINTS = 300  # samples per action dimension kept for a worst episode's plot
SEVERITY_WEIGHT = {"error": 100, "warning": 10, "info": 1}
SPLITS = ("train", "val", "test")


@dataclass
class ReportResult:
    document: dict[str, Any]
    out: Path | None = None
    failures: list[dict[str, Any]] = field(default_factory=list)


@dataclass(frozen=True)
class ReportContext:
    root: str
    contract: Contract
    traced: frozenset[str]  # episodes whose action traces the report draws
    # per traced episode, the raw-stream samples its findings name ({"raw/force": (17, 18)}):
    # a raw stream's finding (T106) counts that stream's own samples, so its times come from its clock
    raw_samples: dict[str, dict[str, tuple[int, ...]]] = field(default_factory=dict)


def _range_counts(arr: np.ndarray, lo: Any, hi: Any, continuous: bool, fraction: float) -> dict[str, list[int]]:
    tol = 1e-6 * (hi - lo)  # V103's notion of "at a bound"
    with np.errstate(invalid="ignore"):
        at = (np.abs(arr - lo) <= tol) | (np.abs(arr - hi) <= tol)
        clipped = (at.mean(axis=0) > fraction) if continuous and len(arr) else np.zeros(arr.shape[1], dtype=bool)
        return {
            "below": (arr < lo - tol).sum(axis=0).tolist(),
            "above": (arr > hi + tol).sum(axis=0).tolist(),
            "at_bound": at.sum(axis=0).tolist(),
            "saturated_episodes": clipped.astype(int).tolist(),
        }


def _trace(ts: np.ndarray | None, arrays: dict[str, np.ndarray], frames: int) -> dict[str, Any]:
    step = max(1, -(-frames // TRACE_POINTS))
    rows = np.arange(0, frames, step)
    t = ts[rows].tolist() if ts is not None and len(ts) == frames else (rows.astype(float)).tolist()
    return {"frames": rows.tolist(), "t": t, "keys": {p: a[rows].tolist() for p, a in sorted(arrays.items())}}


def _raw_times(view: EpisodeView, wanted: dict[str, tuple[int, ...]]) -> dict[str, dict[str, float]]:
    """The times, on the episode's clock, of the raw-stream samples its findings name:
    {"raw/force": {"17": 2.31, ...}} (a sample the stream does not have is left out)."""
    out: dict[str, dict[str, float]] = {}
    for key, samples in sorted(wanted.items()):
        path = f"{key}/timestamps"
        if path not in view.episode.arrays:
            continue
        rts = view.read(path)
        if rts is None or rts.ndim != 1:
            continue
        times = {str(i): float(rts[i]) for i in samples if 0 <= i < len(rts) and np.isfinite(rts[i])}
        if times:
            out[key] = times
    return out


def _raw_samples(worst: list[dict[str, Any]]) -> dict[str, dict[str, tuple[int, ...]]]:
    """Per worst episode, the samples of each raw stream its findings' frames name."""
    out: dict[str, dict[str, tuple[int, ...]]] = {}
    for w in worst:
        for f in w["findings"]:
            key = str(f.get("key") or "")
            if key.startswith("raw/") and f.get("frames"):
                have = out.setdefault(w["episode"], {}).get(key, ())
                out[w["episode"]][key] = tuple(sorted({*have, *(int(x) for x in f["frames"])}))
    return out


def episode_partial(ctx: ReportContext, ref: EpisodeRef) -> dict[str, Any]:
    """One episode's share of every figure (runs in a worker; images are read only for the few
    worst episodes' camera strips)."""
    from democli.stages.metrics import episode_metrics

    with open_episode(Path(ctx.root), ref, ctx.contract) as episode:
        view = EpisodeView(episode, ctx.contract)
        metadata, _ = view.metadata
        hist: dict[str, list[dict[str, Any]]] = {}
        ranges: dict[str, dict[str, list[int]]] = {}
        actions: dict[str, np.ndarray] = {}
        for path, spec in view.value_keys():
            if spec is None:
                continue
            arr = view.values(path)
            if arr is None:
                continue
            hist[path] = [acc.dyadic_partial(arr[:, d]) for d in range(arr.shape[1])]
            if spec.range is not None:
                ranges[path] = _range_counts(
                    arr, *spec.bounds(arr.shape[1]), spec.kind == "continuous", ctx.contract.saturation_fraction
                )
            if path.startswith("actions/"):
                actions[path] = arr
        occupancy: list[list[int]] = []
        for _key, pos in view.positions():
            if pos.shape[1] == 3:
                occupancy.extend(acc.occupancy_partial(pos))
        frames = int(view.frames or 0)
        out: dict[str, Any] = {
            "id": ref.id,
            "metadata": metadata,
            "frames": frames,
            "hist": hist,
            "ranges": ranges,
            "occupancy": occupancy,
            "metrics": episode_metrics(view),
        }
        if ref.id in ctx.traced and frames:
            from democli.visual.show import thumbnails

            out["trace"] = _trace(view.timestamps, actions, frames)
            if ctx.raw_samples.get(ref.id):
                out["trace"]["raw_t"] = _raw_times(view, ctx.raw_samples[ref.id])
            out["trace"]["cameras"] = thumbnails(view)  # a few frames a camera, for the worst episodes only
        return out


def _read_json(path: Path) -> Any:
    return read_json(path, hint="democli verify VERSION re-checks the version's files")


def _text(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, sort_keys=True)


def _lineage_section(version: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, Any] | None]:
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
                        "report": _read_json(step.path / rel),
                    }
                )
        if stage == "filter":
            filter_removed = {"version": step.path.name, "removed": removed}
    return rows, reports, filter_removed


def _findings_section(reports: list[dict[str, Any]], present: set[str]) -> dict[str, Any]:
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


def _histogram_section(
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
                "bimodal": bool(spec is not None and spec.kind == "continuous" and is_bimodal(counts)),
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


def is_bimodal(counts: list[int]) -> bool:
    return acc.is_bimodal(counts)


def _quality_section(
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


def report(
    version: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    new_contract: bool = False,
    force: bool = False,
    run: RunOptions | None = None,
) -> ReportResult:
    """Every figure's numbers for ``version``; with ``out``, the self-contained HTML page too."""
    run = run or RunOptions()
    version = Path(version)
    check_output(version, out)
    inp = open_input(version)
    if inp.manifest is None:
        raise UsageError(
            f"report needs a version folder; {version} has no dataset.json",
            hint=f"make one first: democli validate {version} -o VERSION",
        )
    if out is not None and Path(out).exists() and not force:
        raise OutputExistsError(f"{out} already exists", hint="pass --force to replace it")
    resolved = resolve_contract(inp, contract, new_contract)
    c = resolved.contract
    manifest = inp.manifest
    present = {e["id"] for e in manifest["episodes"]}
    lineage_rows, reports, filter_removed = _lineage_section(version)
    findings = _findings_section(reports, present)
    splits_doc = _read_json(inp.root / "splits.json") if "splits.json" in manifest.get("sidecars", {}) else None
    assignment = (splits_doc or {}).get("episodes", {})
    quality = _read_json(inp.root / "quality.json") if "quality.json" in manifest.get("sidecars", {}) else None
    stats = _read_json(inp.root / "stats.json") if "stats.json" in manifest.get("sidecars", {}) else None

    hists: dict[str, list[acc.Histogram]] = {}
    per_split: dict[str, dict[str, list[acc.Histogram]]] = {s: {} for s in SPLITS}
    ranges: dict[str, dict[str, np.ndarray]] = {}
    grid = acc.Occupancy()
    records, failures, traces = [], [], {}
    traced = frozenset(w["episode"] for w in findings["worst"])
    ctx = ReportContext(str(inp.root), c, traced, _raw_samples(findings["worst"]))
    for p in run_map_ordered(episode_partial, ctx, list(inp.refs), run, failed):
        if p.get("error"):
            failures.append({"episode": p["id"], "message": p["error"]})
            continue
        split = assignment.get(p["id"])
        for path, dims in p["hist"].items():
            targets = [hists.setdefault(path, [acc.Histogram() for _ in dims])]
            if split in per_split:
                targets.append(per_split[split].setdefault(path, [acc.Histogram() for _ in dims]))
            for target in targets:
                for h, part in zip(target, dims):
                    h.add(part)
        for path, r in p["ranges"].items():
            into = ranges.setdefault(path, {k: np.zeros(len(v), dtype=np.int64) for k, v in r.items()})
            for k, v in r.items():
                into[k] += np.asarray(v, dtype=np.int64)
        grid.add(p["occupancy"])
        if "trace" in p:
            traces[p["id"]] = p["trace"]
        records.append(
            {
                "id": p["id"],
                "metadata": p["metadata"],
                "metrics": p["metrics"],
                "frames": p["frames"],
                "annotation": read_annotation(inp.root, p["id"]),
                "split": split,
            }
        )
    document = _document(
        version,
        manifest,
        c,
        lineage_rows,
        findings,
        records,
        hists,
        per_split,
        ranges,
        grid,
        quality,
        filter_removed,
        present,
        splits_doc,
        reports,
        stats,
        traces,
        failures,
    )
    result = ReportResult(document, failures=failures)
    if out is not None:
        from democli.visual.html import render_html

        html = render_html(document)
        out = Path(out)
        write_file_atomically(out, html, force=force)  # a reader never sees half a page
        result.out = out
    return result


def _count(values: Iterable[Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        out[_text(v)] = out.get(_text(v), 0) + 1
    return dict(sorted(out.items()))


def _document(
    version: Path,
    manifest: dict[str, Any],
    c: Contract,
    lineage_rows: Any,
    findings: Any,
    records: list[dict[str, Any]],
    hists: dict[str, Any],
    per_split: dict[str, Any],
    ranges: dict[str, Any],
    grid: Any,
    quality: Any,
    filter_removed: Any,
    present: Any,
    splits_doc: Any,
    reports: Any,
    stats: Any,
    traces: dict[str, Any],
    failures: Any,
) -> dict[str, Any]:
    from democli.stages.filter import coverage_report
    from democli.summary import operator_table

    frames = sum(e["frames"] for e in manifest["episodes"])
    seconds = 0.0
    for r in records:
        d = r["metrics"].get("duration_s")
        seconds += d if d is not None else r["frames"] / c.control_hz
    md = [r["metadata"] or {} for r in records]
    # the one operator table info shows too: the filter's (quality.json) when the version has one
    operators = operator_table(quality, records, c.min_operator_success, c.max_duration_variance)
    coverage = coverage_report(records, c.coverage_axes, c.metadata_allowed, c.min_per_cell)
    emd_rows: dict[str, dict[str, list[Any]]] = {}
    for path in sorted(hists):
        train = per_split["train"].get(path)
        if not train:
            continue
        for other in ("val", "test"):
            hs = per_split[other].get(path)
            if hs:
                emd_rows.setdefault(path, {})[other] = [acc.emd(a, b) for a, b in zip(train, hs)]
    split_report = next((r["report"].get("split") for r in reversed(reports) if r["stage"] == "split"), None)
    probe_report = next((r["report"] for r in reversed(reports) if r["stage"] == "probe"), None)
    workspace = None
    if c.positions:
        workspace = {
            "keys": [str(p) for p in c.positions],
            "cell_m": grid.cell,
            "frames": grid.total,
            "display_cell_m": grid.cell * grid.factor() if grid.cells else None,
            "occupied_cells": len(grid.cells),
            "projections": grid.projections(),
        }
    worst: list[dict[str, Any]] = []
    by_id = {r["id"]: r for r in records}
    for w in findings["worst"]:
        rec = by_id.get(w["episode"])
        worst.append(
            {
                **w,
                "metadata": rec["metadata"] if rec else None,
                "metrics": rec["metrics"] if rec else None,
                "trace": traces.get(w["episode"]),
            }
        )
    findings = {**findings, "worst": worst, "drop_command": drop_command(Path(version), [w["episode"] for w in worst])}
    return {
        "schema": REPORT_SCHEMA,
        "democli": __version__,
        "version": {
            "name": manifest["name"],
            "folder": Path(version).name,
            "path": Path(version).as_posix(),
            "stage": manifest["stage"]["command"],
        },
        "contract": c.info(),
        "summary": {
            "episodes": len(manifest["episodes"]),
            "frames": frames,
            "hours": seconds / 3600.0,
            "control_hz": c.control_hz,
            "by_task": _count(m.get("task_id") for m in md),
            "by_variant": _count(m.get("task_variant") for m in md),
            "by_operator": _count(m.get("operator_id") for m in md if m.get("operator_id") is not None),
            "operator_unknown": sum(1 for m in md if m.get("operator_id") is None),
            "by_split": dict(sorted(splits_doc["counts"].items())) if splits_doc else None,
            "lineage": lineage_rows,
            "unreadable": failures,
        },
        "findings": findings,
        "histograms": _histogram_section(c, hists, ranges),
        "workspace": workspace,
        "coverage": coverage,
        "operators": {
            "min_success": c.min_operator_success,
            "max_duration_cv": c.max_duration_variance,
            **operators,
        },
        "quality": _quality_section(quality, filter_removed, present),
        "splits": None
        if splits_doc is None
        else {
            "counts": dict(sorted(splits_doc["counts"].items())),
            "emd": emd_rows,
            "recorded": split_report.get("action_distance") if split_report else None,
        },
        "normalization": None
        if stats is None
        else {
            "episodes": stats.get("episodes"),
            "episode_count": stats.get("episode_count"),
            "features": stats.get("features", {}),
        },
        "probe": _probe_section(probe_report),
    }


def _probe_section(report: dict[str, Any] | None) -> dict[str, Any] | None:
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


# ---- show -------------------------------------------------------------------------------


@dataclass
class ShowResult:
    out: Path
    episode: str
    frames: int
    video_frames: int | None = None
    marked: list[tuple[str, str, int, int]] = field(default_factory=list)  # camera timeline: code, key, frames


def show(
    version: Path,
    episode: str,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    new_contract: bool = False,
    force: bool = False,
    every: int = 1,
) -> ShowResult:
    """One episode as a picture (``.png``) or a playback (``.mp4``), with its findings marked."""
    from democli.visual import show as render

    version = Path(version)
    inp = open_input(version)
    if inp.manifest is None:
        raise UsageError(
            f"show needs a version folder; {version} has no dataset.json",
            hint=f"make one first: democli validate {version} -o VERSION",
        )
    refs = {ref.id: ref for ref in inp.refs}
    if episode not in refs:
        from democli.summary import nearest_ids

        close = nearest_ids(episode, sorted(refs))
        raise UsageError(
            f"{version} has no episode {episode!r}" + (f"; nearest: {', '.join(close)}" if close else ""),
            hint=f"democli show {version} --list lists its episodes; democli diff OLDER {version} "
            "says which stage removed one and why",
        )
    out = Path(out) if out is not None else Path(f"{episode}.png")
    check_output(version, out)
    suffix = out.suffix.lower()
    if suffix not in (".png", ".mp4"):
        raise UsageError(f"-o {out}: the file must end in .png (a picture) or .mp4 (a playback)")
    if every < 1:
        raise UsageError(f"--every must be 1 or more, got {every}")
    if out.exists() and not force:
        raise OutputExistsError(f"{out} already exists", hint="pass --force to replace it")
    resolved = resolve_contract(inp, contract, new_contract)
    _rows, reports, _ = _lineage_section(version)
    unique: dict[tuple[Any, ...], dict[str, Any]] = {}
    for entry in reports:
        for f in entry["report"].get("findings", []):
            if f.get("episode") == episode:
                unique.setdefault((f["code"], f.get("key"), tuple(f["frames"] or ()), f["message"]), f)
    findings = sorted(unique.values(), key=lambda f: ((f["frames"] or [-1])[0], f["code"]))
    # the episode stays open while drawing: cameras are read when drawn, never whole
    with open_episode(inp.root, refs[episode], resolved.contract) as ep, atomic_file(out, force=force) as tmp:
        view = EpisodeView(ep, resolved.contract)
        data = render.load(view)
        data["camera_findings"] = render.camera_findings(view, findings)
        marked = [(f["code"], f["key"], int(f["frames"][0]), int(f["frames"][1])) for f in data["camera_findings"]]
        if suffix == ".png":
            render.contact_sheet(data, findings, tmp)
            result = ShowResult(out, episode, data["frames"], marked=marked)
        else:
            n = render.playback(data, findings, tmp, every=every)
            result = ShowResult(out, episode, data["frames"], n, marked)
    return result
