"""filter: which episodes to drop, the operator report and the coverage report (docs/filter.md).

Pure functions of per-episode records ``{"id", "metadata", "annotation", "metrics"}``.
"""

from __future__ import annotations

import itertools
import json
import math
from typing import Any

import numpy as np

from democli.annotations.sidecar import for_filter, human_failure_mode
from democli.stages.metrics import SIGNAL_METRIC, resolve_success, score_episodes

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
