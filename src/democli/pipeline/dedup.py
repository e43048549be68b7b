"""dedup: exact and near duplicate episodes, within IN and against another dataset."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from democli.checks import emit
from democli.errors import UsageError
from democli.formats import Input, open_input
from democli.formats.episode import EpisodeRef
from democli.pipeline import (
    Removal,
    ResolvedContract,
    RunOptions,
    VersionPlan,
    carried_sidecars,
    failed,
    open_stage,
    parent_ref,
    removed_sidecar,
    stage_report,
    run_map,
    write_version,
)
from democli.pipeline.links import outside_link_findings
from democli.stages import dedup as stage
from democli.version import read_sidecar

KEEP = ("first", "best")


@dataclass
class DedupResult:
    report: dict[str, Any]
    removed: list[dict[str, Any]]
    out: Path | None
    candidates: int = 0
    cleaned: list[Path] = field(default_factory=list)

    @property
    def episodes(self) -> int:
        return int(self.report["episodes"]["checked"]) - len(self.removed)


def _splits(inp: Input) -> dict[str, str]:
    if inp.manifest is not None and "splits.json" in inp.manifest.get("sidecars", {}):
        data = json.loads(read_sidecar(inp.root, "splits.json"))
        return dict(data.get("episodes", data.get("splits", {})))  # splits.json: {"episodes": {id: split}}
    out = {}
    for ref in inp.refs:  # a reader's split locator: "train:3:12" (split, shard, record)
        if ref.locator and ref.locator.count(":") == 2:
            out[ref.id] = ref.locator.split(":", 1)[0]
    return out


def dedup(
    input_path: Path,
    *,
    out: Path | None = None,
    against: Path | None = None,
    exact_resolution: float = 0.01,
    near_threshold: float = stage.NEAR_THRESHOLD,
    keep: str = "first",
    contract: Path | None = None,
    input_format: str = "auto",
    new_contract: bool = False,
    run: RunOptions | None = None,
) -> DedupResult:
    """Find exact and near duplicates in IN (and against ``against``); with ``out``, drop them."""
    run = run or RunOptions()
    if keep not in KEEP:
        raise UsageError(f"--keep must be one of {', '.join(KEEP)}; got {keep!r}")
    if not exact_resolution > 0 or not near_threshold >= 0:
        raise UsageError("--exact-resolution must be above 0 and --near-threshold 0 or more")
    inp, resolved = open_stage(
        "dedup",
        input_path,
        out,
        contract=contract,
        new_contract=new_contract,
        run=run,
        input_format=input_format,
        contract_optional=True,
    )
    other = open_input(Path(against), "auto", follow_symlinks=run.follow_symlinks) if against is not None else None

    ctx = stage.FingerprintContext(str(inp.root), exact_resolution)
    prints = run_map(stage.fingerprint, ctx, list(inp.refs), run, failed)
    items = [("", p) for p in prints]
    if other is not None:
        octx = stage.FingerprintContext(str(other.root), exact_resolution)
        items += [("against", p) for p in run_map(stage.fingerprint, octx, list(other.refs), run, failed)]
    usable = [(origin, p) for origin, p in items if "error" not in p and "skip" not in p]
    skipped = sorted(p["id"] for origin, p in items if ("error" in p or "skip" in p) and origin == "")
    # Episodes read but with nothing to compare (0 frames, 0 action dimensions): why, per id.
    skip_reasons = {
        p["id"]: p["skip"] for origin, p in sorted(items, key=lambda op: op[1]["id"]) if "skip" in p and origin == ""
    }
    ids = [p["id"] for _, p in usable]
    protected = [origin == "against" for origin, _ in usable]

    # Edges: exact (same hash) and near (DTW only on the candidate pairs of the signature grid).
    edges: dict[int, list[tuple[int, float]]] = {}
    kinds: dict[tuple[int, int], str] = {}

    def add(i: int, j: int, d: float, kind: str) -> None:
        edges.setdefault(i, []).append((j, d))
        edges.setdefault(j, []).append((i, d))
        kinds[(min(i, j), max(i, j))] = kind

    by_hash: dict[str, list[int]] = {}
    for i, (_, p) in enumerate(usable):
        by_hash.setdefault(p["hash"], []).append(i)
    for group in by_hash.values():
        for a in group[1:]:
            add(group[0], a, 0.0, "exact")
    candidates = 0
    if len(usable) > 1:
        dims = {p["dims"] for _, p in usable}
        for dim in sorted(dims):
            members = [i for i, (_, p) in enumerate(usable) if p["dims"] == dim]
            sigs = np.array([usable[i][1]["signature"] for i in members])
            radius = max(near_threshold, 1e-6) * stage.SIGNATURE_RADIUS_FACTOR
            near, _proposed = stage.candidate_pairs(sigs, radius)
            candidates += len(near)
            for a, b in near.tolist():
                i, j = members[a], members[b]
                if (min(i, j), max(i, j)) in kinds:
                    continue
                d = stage.dtw_distance(usable[i][1]["sequence"], usable[j][1]["sequence"])
                if d < near_threshold:
                    add(i, j, d, "near")
    scores = _scores(inp, resolved, [p for _, p in usable], protected, run) if keep == "best" else None
    order = stage.keep_order(ids, protected, scores)
    removed_idx = stage.resolve_duplicates(order, edges, protected)

    splits = _splits(inp)
    findings: list[tuple[str, dict[str, Any]]] = []
    pairs: list[dict[str, Any]] = []
    for (i, j), kind in sorted(kinds.items(), key=lambda kv: (ids[kv[0][0]], ids[kv[0][1]])):
        if protected[i] and protected[j]:
            continue
        # The finding sits on the episode that would go: the unprotected one, else the later id.
        a, b = (i, j) if (protected[j] or (not protected[i] and ids[i] > ids[j])) else (j, i)
        d = next(dd for jj, dd in edges[a] if jj == b)
        what = "exact duplicate" if kind == "exact" else f"near duplicate (DTW distance {d:.4g} < {near_threshold:g})"
        if protected[b]:
            code, suffix = "Q304", " of the --against dataset"
        elif splits.get(ids[a]) and splits.get(ids[b]) and splits[ids[a]] != splits[ids[b]]:
            code, suffix = "Q303", f" ({ids[a]} is in {splits[ids[a]]}, {ids[b]} in {splits[ids[b]]}): split leakage"
        else:
            code, suffix = ("Q301" if kind == "exact" else "Q302"), ""
        findings.append((ids[b], emit(code, f"{what} of {ids[b]}{suffix}", episode=ids[a])))
        pairs.append({"episode": ids[a], "twin": ids[b], "code": code, "distance": round(d, 6)})
    findings += [("", f) for f in _unread(items, inp, Path(input_path), other, against)]
    # --against's own problems (no episode of IN) first, then by episode.
    findings.sort(key=lambda tf: (tf[1]["episode"] is not None, tf[1]["episode"] or "", tf[1]["code"], tf[0]))
    pairs.sort(key=lambda p: (p["episode"], p["code"], p["twin"]))
    removed = []
    for i, (j, d) in sorted(removed_idx.items(), key=lambda kv: ids[kv[0]]):
        kind = kinds[(min(i, j), max(i, j))] if (min(i, j), max(i, j)) in kinds else "near"
        removed.append(
            Removal(
                ids[i],
                "duplicate",
                f"{'exact' if kind == 'exact' else 'near'} duplicate of {ids[j]}"
                + (" (--against dataset)" if protected[j] else ""),
                ("Q304" if protected[j] else ("Q301" if kind == "exact" else "Q302"),),
                kept=ids[j],
                distance=round(d, 6),
                score=round(scores[i], 6) if scores is not None else None,
            ).to_dict()
        )
    report = stage_report(
        "dedup",
        resolved.contract if resolved else None,
        len(inp.refs) + len(inp.outside_links),
        [f for _, f in findings],
        run,
        skipped=skipped,
        near_threshold=near_threshold,
        exact_resolution=exact_resolution,
        keep=keep,
    )
    on = {(f["episode"], f["code"]) for f in report["findings"]}
    report["dedup"] = {"pairs": [p for p in pairs if (p["episode"], p["code"]) in on], "skipped": skip_reasons}
    result = DedupResult(report, removed, None, candidates)
    if out is not None:
        result.out = Path(out)
        options = {
            "exact_resolution": exact_resolution,
            "near_threshold": near_threshold,
            "keep": keep,
            "against": _name(other, against) if other is not None else None,
        }
        assert resolved is not None  # -o needs a version folder, and every version holds its contract
        result.cleaned = _write(inp, Path(out), resolved, report, removed, options, run.force)
    return result


def _unread(
    items: list[tuple[str, dict[str, Any]]], inp: Input, input_path: Path, other: Input | None, against: Path | None
) -> list[dict[str, Any]]:
    """F106 for each episode whose fingerprint could not be read and F108 for each link left
    out: none of them was compared, so a duplicate among them would go unseen. An --against
    episode's finding has no episode (its id is not one of IN's) and names the folder instead."""
    out: list[dict[str, Any]] = []
    for origin, p in items:
        if "error" not in p:
            continue
        error = f"{p['error']} ({p['kind']})"
        if origin == "":
            out.append(
                emit("F106", f"reading the episode failed: {error}; not compared for duplicates", episode=p["id"])
            )
        else:
            out.append(
                emit(
                    "F106",
                    f"--against {_name(other, against)}: reading episode {p['id']} failed: "
                    f"{error}; not compared for duplicates",
                )
            )
    out += outside_link_findings(inp, input_path)
    if other is not None:
        out += outside_link_findings(other, f"the --against folder {_name(other, against)}", episodes=False)
    return out


def _name(other: Input | None, against: Path | None) -> str:
    """How the --against dataset is named in what dedup writes: never a machine path."""
    if other is not None and other.manifest:
        return str(other.manifest["name"])
    return Path(against).name if against is not None else "(--against)"


@dataclass(frozen=True)
class QualityContext:
    root: str
    contract: Any


def measure_quality(ctx: QualityContext, ref: EpisodeRef) -> dict[str, Any]:
    """Variant, success and raw quality metrics of one episode (runs in a worker), as filter's."""
    from democli.checks.view import EpisodeView
    from democli.formats import READERS
    from democli.stages.metrics import episode_metrics, resolve_success

    with READERS[ref.format].open(Path(ctx.root), ref) as episode:
        view = EpisodeView(episode, ctx.contract)
        metadata, _ = view.metadata
        metadata = metadata if isinstance(metadata, dict) else {}
        success, _source = resolve_success(metadata)
        return {
            "id": ref.id,
            "variant": metadata.get("task_variant"),
            "success": success,
            "metrics": episode_metrics(view),
        }


def _scores(
    inp: Input, resolved: ResolvedContract | None, prints: list[dict[str, Any]], protected: list[bool], run: RunOptions
) -> list[float]:
    """Composite quality score (democli.stages.metrics, as filter computes it) of each usable
    episode; IN's episodes are scored against the others of their variant in IN. ``--against``
    episodes are kept whatever their score, so they get 0."""
    from democli.stages.metrics import score_episodes

    if resolved is None:
        raise UsageError(
            "--keep best needs a contract to compute quality metrics", hint="pass --contract PATH, or use --keep first"
        )
    ctx = QualityContext(str(inp.root), resolved.contract)
    records = run_map(
        measure_quality,
        ctx,
        list(inp.refs),
        run,
        lambda ref, f: {"id": ref.id, "variant": None, "success": None, "metrics": {}},
    )
    scored = score_episodes(records)
    return [0.0 if prot else float(scored.get(p["id"], {}).get("score", 0.0)) for p, prot in zip(prints, protected)]


def _write(
    inp: Input,
    out: Path,
    resolved: ResolvedContract,
    report: dict[str, Any],
    removed: list[dict[str, Any]],
    options: dict[str, Any],
    force: bool,
) -> list[Path]:
    gone = {r["episode"] for r in removed}
    episodes, files = [], {}
    for entry in inp.version["episodes"]:
        if entry["id"] in gone:
            continue
        files[entry["source"]["path"]] = inp.root / entry["source"]["path"]
        episodes.append(entry)
    sidecars: dict[str, Any] = dict(carried_sidecars(inp))
    sidecars["reports/dedup.json"] = report
    sidecars["removed.json"] = removed_sidecar("dedup", removed)
    plan = VersionPlan("dedup", options, inp.version["name"], resolved, episodes, files, sidecars, parent_ref(inp, out))
    return write_version(out, plan, force)
