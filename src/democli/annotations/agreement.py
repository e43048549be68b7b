"""Inter-annotator agreement on success labels and sub-task boundaries (docs/annotations.md).

Success: for every pair of annotators, over the episodes both labelled, raw agreement
p_o and Cohen's kappa (p_o - p_e) / (1 - p_e), where p_e sums, over the two labels, the
product of each annotator's share of that label. With more than two annotators the
overall raw agreement pools every pair's comparisons (matches / comparisons) and the
overall kappa is the mean of the pairwise kappas (Light's kappa). Kappa is undefined
(null) for a pair whose expected agreement is 1 (both gave one label only).

Boundaries: for every pair and every episode both segmented, each sub-task's start (the
first segment's excepted) agrees when the two are within the tolerance; a label only one
of them marked is a disagreement.
"""

from __future__ import annotations

import itertools
from typing import Any

from democli.annotations.sidecar import boundary_frames


def cohen_kappa(a: list[bool], b: list[bool]) -> tuple[float, float | None]:
    """(raw agreement, kappa) of two equally long label lists."""
    n = len(a)
    if n == 0 or n != len(b):
        raise ValueError("two non-empty label lists of equal length are needed")
    p_o = sum(x == y for x, y in zip(a, b)) / n
    pa, pb = sum(a) / n, sum(b) / n
    p_e = pa * pb + (1 - pa) * (1 - pb)
    kappa = None if p_e >= 1.0 else (p_o - p_e) / (1 - p_e)
    return p_o, kappa


def agreement(docs: dict[str, dict[str, Any]], tolerance: int) -> dict[str, Any]:
    """``docs``: sidecars by episode id. Pairwise and overall figures, and the episodes to adjudicate."""
    names = sorted({n for d in docs.values() for n in d.get("annotators", {})})
    pairs = []
    matches = comparisons = 0
    b_ok = b_all = 0
    by_label: dict[str, list[int]] = {}
    disputed: dict[str, dict[str, Any]] = {}
    for x, y in itertools.combinations(names, 2):
        a, b, eps = [], [], []
        bx = bn = 0
        for eid in sorted(docs):
            ann = docs[eid].get("annotators", {})
            if x not in ann or y not in ann:
                continue
            sx, sy = ann[x].get("success"), ann[y].get("success")
            if isinstance(sx, bool) and isinstance(sy, bool):
                a.append(sx)
                b.append(sy)
                eps.append(eid)
                if sx != sy:
                    disputed.setdefault(eid, {"success": {}, "boundaries": []})["success"].update({x: sx, y: sy})
            gx, gy = ann[x].get("segments") or [], ann[y].get("segments") or []
            if gx and gy:
                fx, fy = boundary_frames(gx), boundary_frames(gy)
                for label in sorted(set(fx) | set(fy)):
                    ok = label in fx and label in fy and abs(fx[label] - fy[label]) <= tolerance
                    row = by_label.setdefault(label, [0, 0])
                    row[0] += ok
                    row[1] += 1
                    bx += ok
                    bn += 1
                    if not ok:
                        disputed.setdefault(eid, {"success": {}, "boundaries": []})["boundaries"].append(
                            {"label": label, x: fx.get(label), y: fy.get(label)}
                        )
        pair: dict[str, Any] = {
            "annotators": [x, y],
            "episodes": len(a),
            "raw_agreement": None,
            "kappa": None,
            "boundaries": bn,
            "boundary_agreement": bx / bn if bn else None,
        }
        if a:
            pair["raw_agreement"], pair["kappa"] = cohen_kappa(a, b)
            matches += sum(p == q for p, q in zip(a, b))
            comparisons += len(a)
        b_ok += bx
        b_all += bn
        pairs.append(pair)
    kappas = [p["kappa"] for p in pairs if p["kappa"] is not None]
    return {
        "annotators": names,
        "episodes": len(docs),
        "pairs": pairs,
        "success": {
            "comparisons": comparisons,
            "raw_agreement": matches / comparisons if comparisons else None,
            "kappa": sum(kappas) / len(kappas) if kappas else None,
        },
        "boundaries": {
            "tolerance_frames": tolerance,
            "comparisons": b_all,
            "agreement": b_ok / b_all if b_all else None,
            "by_label": {
                k: {"agree": v[0], "comparisons": v[1], "agreement": v[0] / v[1]} for k, v in sorted(by_label.items())
            },
        },
        "disagreements": [{"episode": eid, **disputed[eid]} for eid in sorted(disputed)],
    }
