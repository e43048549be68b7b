"""filter: quality metrics and composite scores; with -o, a version without the dropped episodes."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from democli import __version__
from democli.errors import UsageError
from democli.formats.episode import EpisodeRef
from democli.checks import emit
from democli.pipeline import (StageContext, episode_view, RunOptions, VersionPlan, carried_sidecars, failed, open_stage, parent_ref,
                              read_failures, run_map, stage_report, write_version)
from democli.pipeline.links import outside_link_findings
from democli.pipeline.split import same_episodes_plan
from democli.stages import filter as stage
from democli.stages.metrics import episode_metrics, parse_weights
from democli.annotations.sidecar import read as read_annotation


@dataclass
class FilterResult:
    report: dict[str, Any]
    quality: dict[str, Any]
    removed: list[dict[str, Any]]
    out: Path | None = None
    cleaned: list[Path] = field(default_factory=list)


def measure(ctx: StageContext, ref: EpisodeRef) -> dict[str, Any]:
    """Metadata and raw quality metrics of one episode (runs in a worker)."""
    with episode_view(ctx, ref) as view:
        metadata, _ = view.metadata
        return {"id": ref.id, "metadata": metadata, "metrics": episode_metrics(view)}


def filter_episodes(input_path: Path, *, out: Path | None = None, contract: Path | None = None,
                    drop_bottom: float | None = None, weights: str | None = None, keep_failures: bool = False,
                    new_contract: bool = False, input_format: str = "auto",
                    run: RunOptions | None = None) -> FilterResult:
    """Score every episode, decide drops (DESIGN §6); with ``out``, write the filtered version."""
    if drop_bottom is not None and not 0 <= drop_bottom < 1:
        raise UsageError(f"--drop-bottom must be at least 0 and below 1, got {drop_bottom:g}")
    w = parse_weights(weights)
    run = run or RunOptions()
    inp, resolved = open_stage("filter", input_path, out, contract=contract, new_contract=new_contract,
                               run=run, input_format=input_format)
    c = resolved.contract
    raw = run_map(measure, StageContext(str(inp.root), c), list(inp.refs), run, failed)
    findings = read_failures(raw, "kept, unscored")
    links = outside_link_findings(inp, input_path)
    findings = sorted(findings + links, key=lambda f: f["episode"])
    records = stage.prepare([{**r, "annotation": read_annotation(inp.root, r["id"])} for r in raw if not r.get("error")])
    decisions = stage.decide(records, w, drop_bottom, keep_failures)
    basis = stage.score_basis(records, w, drop_bottom)
    operators = stage.operator_report(records, c.min_operator_success, c.max_duration_variance)
    kept_records = [r for r in records if decisions[r["id"]]["dropped"] is None]
    coverage = stage.coverage_report(kept_records, c.coverage_axes, c.metadata_allowed, c.min_per_cell)
    for op, row in operators.items():
        if row["flags"]:
            findings.append(emit("Q201", key="metadata/operator_id",
                                 message=f"operator {op}: {'; '.join(row['flags'])} ({row['episodes']} episodes)"))
    for cell in coverage["under_filled"]:
        name = ",".join(f"{k}={v}" for k, v in cell["cell"].items())
        findings.append(emit("Q202", key=f"coverage/{name}",
                             message=f"{cell['episodes']} episodes in {name}; {cell['needed']} more needed "
                                 f"(min_per_cell {coverage['min_per_cell']})"))
    episodes_q, removed = {}, []
    for r in records:
        d = decisions[r["id"]]
        entry = {"metrics": r["metrics"], "success": r["success"], "success_source": r["success_source"],
                 "variant": r["variant"], "operator": r["operator"], "failure_mode": r["failure_mode"],
                 **{k: v for k, v in d.items() if k != "dropped"}}
        if d["dropped"] is None:
            episodes_q[r["id"]] = entry
        else:
            message = ("failed and not tagged as an intended failure (no failure_mode)" if d["dropped"] == "failure"
                       else f"score {d['score']:.4f} in the bottom {basis[r['variant']]['drop_bottom']:g} of "
                            f"{r['variant']}")
            removed.append({"episode": r["id"], "reason": d["dropped"], "codes": [], "message": message,
                            "kept": None, "distance": None, "score": d.get("score"),
                            "metrics": {**r["metrics"], **{k: v for k, v in entry.items() if k != "metrics"}}})
    quality = {"democli": __version__, "weights": w, "drop_bottom": drop_bottom, "keep_failures": keep_failures,
               "episodes": episodes_q, "operators": operators, "unknown_operators": stage.unknown_operators(records),
               "score_basis": basis, "coverage": coverage}
    counts = {"failure": sum(1 for x in removed if x["reason"] == "failure"),
              "score": sum(1 for x in removed if x["reason"] == "score")}
    report = stage_report("filter", c, len(raw) + len(inp.outside_links), findings, run,
                          filter={"kept": len(episodes_q), "removed": counts, "operators": operators,
                                  "unknown_operators": quality["unknown_operators"], "score_basis": basis,
                                  "under_filled": coverage["under_filled"]})
    result = FilterResult(report, quality, removed)
    if out is not None:
        result.out = Path(out)
        dropped = {x["episode"] for x in removed}
        episodes_m, files = same_episodes_plan(inp, {e["id"] for e in inp.manifest["episodes"]} - dropped)
        sidecars: dict[str, Any] = dict(carried_sidecars(inp))
        for rel in list(sidecars):  # a dropped episode's annotation leaves with it
            if rel.startswith("annotations/") and Path(rel).stem in dropped:
                del sidecars[rel]
        sidecars["quality.json"] = quality
        sidecars["removed.json"] = {"stage": "filter", "removed": removed}
        sidecars["reports/filter.json"] = report
        options = {"drop_bottom": drop_bottom, "weights": w, "keep_failures": keep_failures}
        plan = VersionPlan("filter", options, inp.manifest["name"], resolved, episodes_m, files, sidecars,
                           parent_ref(inp, Path(out)))
        result.cleaned = write_version(Path(out), plan, run.force)
    return result
