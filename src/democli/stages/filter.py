"""filter: which episodes to drop, the operator report and the coverage report (docs/filter.md).

Pure functions of per-episode records ``{"id", "metadata", "annotation", "metrics"}``, and the
stage (``FilterStage``) that maps ``measure`` over a version and decides from them.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from democli import __version__
from democli.annotations.sidecar import for_filter, human_failure_mode
from democli.annotations.sidecar import read as read_annotation
from democli.checks import emit
from democli.errors import UsageError
from democli.formats import Input
from democli.formats.episode import EpisodeRef
from democli.report import REPORT_SCHEMA
from democli.stages.base import Outcome, Removal, Setup, Stage, StageContext, StageResult, episode_view
from democli.stages.metrics import SIGNAL_METRIC, episode_metrics, resolve_success, score_episodes

DEFAULT_DROP_BOTTOM = 0.10
MIN_SIGNALS = 2  # a score resting on fewer informative signals drops nothing unless asked to


UNKNOWN = "(unknown)"  # a missing or null metadata value: unknown, never a value called "null"


def _text(value: Any) -> str:
    if value is None:
        return UNKNOWN
    return value if isinstance(value, str) else json.dumps(value, sort_keys=True)


def prepare(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Add success (by precedence), its source, variant, operator and failure_mode to each record."""
    out = []
    for r in sorted(records, key=lambda r: r["id"]):
        md = r.get("metadata") or {}
        # A sidecar (docs/annotations.md): a person's label outranks metadata, a machine's does not.
        success, source = resolve_success(md, for_filter(r.get("annotation")))
        failure_mode = human_failure_mode(r.get("annotation")) or md.get("failure_mode")
        out.append(
            {
                **r,
                "success": success,
                "success_source": source,
                "variant": _text(md.get("task_variant")),
                "operator": md.get("operator_id"),
                "failure_mode": failure_mode,
            }
        )
    return out


def signals(group: list[dict[str, Any]], weights: dict[str, float]) -> list[str]:
    """The score components that tell this group's episodes apart: a weighted component with a
    known value (a success label, a metric that could be computed) on at least one episode.
    Without positions there is no jerk, efficiency or pause; without labels, no success."""
    out = []
    for name in sorted(weights):
        if weights[name] <= 0:
            continue
        if name == "success":
            known = any(r["success"] is not None for r in group)
        else:
            metric = SIGNAL_METRIC[name]
            known = any(r["metrics"].get(metric) is not None for r in group)
        if known:
            out.append(name)
    return out


def decide(
    records: list[dict[str, Any]], weights: dict[str, float], drop_bottom: float | None, keep_failures: bool
) -> dict[str, dict[str, Any]]:
    """Per id: ``{"label", "dropped" (None | "failure" | "score"), "score", ...}``.

    Failures not tagged as intended (``failure_mode`` set, or ``keep_failures``) are
    dropped; tagged ones are kept, labelled and never ranked. Of the rest, the lowest
    ``floor(drop_bottom * n)`` of each task variant by score, ties by id, are dropped.
    ``drop_bottom`` None is the default: DEFAULT_DROP_BOTTOM where the variant's score rests
    on at least MIN_SIGNALS signals, else nothing (a score built on duration alone would just
    drop the longest demonstrations). An unknown success is never a failure.
    """
    out: dict[str, dict[str, Any]] = {}
    ranked = []
    for r in records:
        if r["success"] is False:
            intended = bool(r["failure_mode"]) or keep_failures
            out[r["id"]] = {
                "label": "intended_failure" if intended else "failure",
                "dropped": None if intended else "failure",
                "score": None,
            }
        else:
            ranked.append(r)
    scores = score_episodes(ranked, weights)
    by_variant: dict[str, list[dict]] = {}
    for r in ranked:
        by_variant.setdefault(r["variant"], []).append(r)
    for _variant, group in sorted(by_variant.items()):
        order = sorted(group, key=lambda r: (scores[r["id"]]["score"], r["id"]))
        used = signals(group, weights)
        share = drop_bottom if drop_bottom is not None else (DEFAULT_DROP_BOTTOM if len(used) >= MIN_SIGNALS else 0.0)
        cut = math.floor(share * len(group) + 1e-9)
        for rank, r in enumerate(order):
            out[r["id"]] = {
                "label": "ranked",
                "dropped": "score" if rank < cut else None,
                "rank_in_variant": rank,
                "signals": used,
                **scores[r["id"]],
            }
    return out


def score_basis(records: list[dict[str, Any]], weights: dict[str, float], drop_bottom: float | None) -> dict[str, Any]:
    """Per variant, the signals its score rests on, the share dropped by score and why."""
    by_variant: dict[str, list[dict]] = {}
    for r in records:
        if r["success"] is not False:
            by_variant.setdefault(r["variant"], []).append(r)
    out = {}
    for variant, group in sorted(by_variant.items()):
        used = signals(group, weights)
        if drop_bottom is not None:
            share, why = drop_bottom, "--drop-bottom given"
        elif len(used) >= MIN_SIGNALS:
            share, why = DEFAULT_DROP_BOTTOM, f"default: the score rests on {len(used)} signals"
        else:
            share, why = (
                0.0,
                (
                    f"the score rests on {len(used)} signal{'s' if len(used) != 1 else ''}"
                    f"{' (' + ', '.join(used) + ')' if used else ''}; nothing is dropped by score "
                    f"unless --drop-bottom is given"
                ),
            )
        out[variant] = {"signals": used, "drop_bottom": share, "reason": why}
    return out


def operator_report(records: list[dict[str, Any]], min_success: float, max_cv: float) -> dict[str, Any]:
    """Per operator: episodes, success rate, mean duration and its coefficient of variation, smoothness.

    An episode without ``operator_id`` has an unknown operator: it is in no row (there is no
    operator called "null" to flag); ``unknown_operators`` counts such episodes."""
    by_op: dict[str, list[dict]] = {}
    for r in records:
        if r["operator"] is not None:
            by_op.setdefault(_text(r["operator"]), []).append(r)
    out = {}
    for op, rs in sorted(by_op.items()):
        known = [r["success"] for r in rs if r["success"] is not None]
        durations = np.array([r["metrics"]["duration_s"] for r in rs if r["metrics"].get("duration_s") is not None])
        smooth = [r["metrics"]["smoothness"] for r in rs if r["metrics"].get("smoothness") is not None]
        rate = sum(known) / len(known) if known else None
        mean = float(durations.mean()) if durations.size else None
        cv = float(durations.std() / durations.mean()) if durations.size and durations.mean() > 0 else None
        flags = []
        if rate is not None and rate < min_success:
            flags.append(f"success rate {rate:.0%} under {min_success:.0%}")
        if cv is not None and cv > max_cv:
            flags.append(f"duration coefficient of variation {cv:.2f} over {max_cv:g}")
        out[op] = {
            "episodes": len(rs),
            "success_rate": rate,
            "mean_duration_s": mean,
            "duration_cv": cv,
            "smoothness": float(np.mean(smooth)) if smooth else None,
            "flags": flags,
        }
    return out


def unknown_operators(records: list[dict[str, Any]]) -> int:
    return sum(1 for r in records if r["operator"] is None)


def coverage_report(
    records: list[dict[str, Any]], axes: tuple[str, ...], allowed: dict[str, tuple], min_per_cell: int
) -> dict[str, Any]:
    """Counts over the Cartesian product of the axes' values (declared allowed values plus those seen)."""
    if not axes:
        return {"axes": [], "cells": [], "under_filled": [], "min_per_cell": min_per_cell}
    values = []
    for a in axes:
        seen = {_text((r.get("metadata") or {}).get(a)) for r in records}
        values.append(sorted(seen | {_text(v) for v in allowed.get(a, ())}))
    counts: dict[tuple, int] = {}
    for r in records:
        md = r.get("metadata") or {}
        cell = tuple(_text(md.get(a)) for a in axes)
        counts[cell] = counts.get(cell, 0) + 1
    cells, under = [], []
    for cell in itertools.product(*values):
        n = counts.get(cell, 0)
        row = {"cell": dict(zip(axes, cell)), "episodes": n}
        cells.append(row)
        if n < min_per_cell:
            under.append({**row, "needed": min_per_cell - n})
    return {"axes": list(axes), "min_per_cell": min_per_cell, "cells": cells, "under_filled": under}


# -- the stage ---------------------------------------------------------------------------------


def measure(ctx: StageContext, ref: EpisodeRef) -> dict[str, Any]:
    """Metadata and raw quality metrics of one episode (runs in a worker)."""
    with episode_view(ctx, ref) as view:
        metadata, _ = view.metadata
        return {"id": ref.id, "metadata": metadata, "metrics": episode_metrics(view)}


def check_ids(ids: list[str], known: set[str], option: str, path: Path) -> None:
    """Refuse ids the input does not hold, each with the nearest known ids."""
    import difflib

    unknown = [i for i in ids if i not in known]
    if not unknown:
        return
    shown = []
    for i in unknown[:5]:
        near = difflib.get_close_matches(i, sorted(known), n=3, cutoff=0.6)
        shown.append(f"{i} (nearest: {', '.join(near)})" if near else i)
    more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
    raise UsageError(
        f"{option} {path}: {len(unknown)} id(s) not in the input: {'; '.join(shown)}{more}; nothing was written",
        hint="democli info IN lists the episode ids; fix or remove these lines",
    )


def _every_id(inp: Input) -> set[str]:
    return {r.id for r in inp.refs} | {e["id"] for e in (inp.manifest or {}).get("episodes", [])}


@dataclass
class FilterResult(StageResult):
    report: dict[str, Any]
    quality: dict[str, Any]
    removed: list[dict[str, Any]]
    out: Path | None = None
    cleaned: list[Path] = field(default_factory=list)


class FilterStage(Stage[FilterResult]):
    """Score every episode and decide drops (DESIGN §6); with -o, a version without them.

    ``ids``: a --keep-ids (``keep``) or --drop-ids list, which then alone decides what is
    dropped (reason ``list``), every id checked against the input first."""

    name = "filter"
    removes = True
    unread = "kept, unscored"
    map = measure

    def __init__(
        self,
        weights: dict[str, float],
        drop_bottom: float | None = None,
        keep_failures: bool = False,
        ids: list[str] | None = None,
        keep: bool = False,
        listed: Path | None = None,
        option: str = "",
    ) -> None:
        self.weights, self.drop_bottom, self.keep_failures = weights, drop_bottom, keep_failures
        self.ids, self.keep, self.listed, self.option = ids, keep, listed, option

    def prepare(self, setup: Setup) -> None:
        if self.ids is not None and self.listed is not None:  # before anything is read or written
            check_ids(self.ids, _every_id(setup.inp), self.option, self.listed)

    def context(self, setup: Setup) -> StageContext:
        return StageContext(str(setup.inp.root), setup.contract)

    def reduce(self, setup: Setup, results: Iterable[dict[str, Any]]) -> Outcome:
        inp, c, w, ids = setup.inp, setup.contract, self.weights, self.ids
        raw = list(results)
        findings = list(setup.unread)
        records = prepare([{**r, "annotation": read_annotation(inp.root, r["id"])} for r in raw if not r.get("error")])
        drop_bottom, keep_failures = self.drop_bottom, self.keep_failures
        if ids is not None:  # the list decides alone: nothing dropped by score or as a failure
            drop_bottom, keep_failures = 0.0, True
        decisions = decide(records, w, drop_bottom, keep_failures)
        chosen = set(ids or ())
        listed_out = {i for i in _every_id(inp) if (i not in chosen) == self.keep} if ids is not None else set()
        for eid in listed_out & set(decisions):
            decisions[eid]["dropped"] = "list"
        basis = score_basis(records, w, drop_bottom)
        operators = operator_report(records, c.min_operator_success, c.max_duration_variance)
        kept_records = [r for r in records if decisions[r["id"]]["dropped"] is None]
        coverage = coverage_report(kept_records, c.coverage_axes, c.metadata_allowed, c.min_per_cell)
        for op, row in operators.items():
            if row["flags"]:
                findings.append(
                    emit(
                        "Q201",
                        key="metadata/operator_id",
                        message=f"operator {op}: {'; '.join(row['flags'])} ({row['episodes']} episodes)",
                    )
                )
        for cell in coverage["under_filled"]:
            name = ",".join(f"{k}={v}" for k, v in cell["cell"].items())
            findings.append(
                emit(
                    "Q202",
                    key=f"coverage/{name}",
                    message=f"{cell['episodes']} episodes in {name}; {cell['needed']} more needed "
                    f"(min_per_cell {coverage['min_per_cell']})",
                )
            )
        listed_name = self.listed.name if self.listed is not None else ""
        said = f"not in {self.option} {listed_name}" if self.keep else f"listed in {self.option} {listed_name}"
        episodes_q, removed = {}, []
        for r in records:
            d = decisions[r["id"]]
            entry = {
                "metrics": r["metrics"],
                "success": r["success"],
                "success_source": r["success_source"],
                "variant": r["variant"],
                "operator": r["operator"],
                "failure_mode": r["failure_mode"],
                **{k: v for k, v in d.items() if k != "dropped"},
            }
            if d["dropped"] is None:
                episodes_q[r["id"]] = entry
            else:
                message = (
                    said
                    if d["dropped"] == "list"
                    else "failed and not tagged as an intended failure (no failure_mode)"
                    if d["dropped"] == "failure"
                    else f"score {d['score']:.4f} in the bottom {basis[r['variant']]['drop_bottom']:g} of {r['variant']}"
                )
                metrics = {**r["metrics"], **{k: v for k, v in entry.items() if k != "metrics"}}
                removed.append(Removal(r["id"], d["dropped"], message, score=d.get("score"), metrics=metrics))
        # An episode that could not be read is dropped by the list all the same.
        removed += [Removal(eid, "list", said) for eid in sorted(listed_out - {r["id"] for r in records})]
        removed.sort(key=lambda x: x.episode)
        quality = {
            "schema": REPORT_SCHEMA,
            "democli": __version__,
            "weights": w,
            "drop_bottom": drop_bottom,
            "keep_failures": keep_failures,
            "episodes": episodes_q,
            "operators": operators,
            "unknown_operators": unknown_operators(records),
            "score_basis": basis,
            "coverage": coverage,
        }
        counts = {
            "failure": sum(1 for x in removed if x.reason == "failure"),
            "score": sum(1 for x in removed if x.reason == "score"),
        }
        if ids is not None:
            counts["list"] = len(removed)
        options: dict[str, Any] = {"drop_bottom": drop_bottom, "weights": w, "keep_failures": keep_failures}
        if ids is not None:
            options["keep_ids" if self.keep else "drop_ids"] = sorted(ids)
        section = {
            "kept": len(episodes_q),
            "removed": counts,
            "operators": operators,
            "unknown_operators": quality["unknown_operators"],
            "score_basis": basis,
            "under_filled": coverage["under_filled"],
        }
        return Outcome(
            len(raw) + len(inp.outside_links),
            findings,
            sections={"filter": section},
            removals=removed,
            sidecars={"quality.json": quality},
            options=options,
            extra={"quality": quality},
        )

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> FilterResult:
        return FilterResult(report, outcome.extra["quality"], [r.to_dict() for r in outcome.removals])
