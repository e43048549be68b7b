"""split: assign every episode to train / val / test; with -o, write splits.json into a new version."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from democli import __version__
from democli.checks import emit
from democli.contract import Contract
from democli.errors import InputError, UsageError
from democli.formats import Input
from democli.formats.episode import EpisodeRef
from democli.pipeline import (
    StageContext,
    episode_view,
    RunOptions,
    VersionPlan,
    carried_sidecars,
    failed,
    open_stage,
    parent_ref,
    read_failures,
    run_map,
    stage_report,
    write_version,
)
from democli.pipeline.links import outside_link_findings
from democli.stages import split as stage
from democli.safepath import read_named_text
from democli.version import MANIFEST, SIDECAR_LIMIT, read_manifest, read_sidecar


@dataclass
class SplitResult:
    report: dict[str, Any]
    splits: dict[str, Any]
    out: Path | None = None
    cleaned: list[Path] = field(default_factory=list)


def episode_facts(ctx: StageContext, ref: EpisodeRef) -> dict[str, Any]:
    """Metadata and a few action frames of one episode (runs in a worker)."""
    with episode_view(ctx, ref) as view:
        metadata, _ = view.metadata
        arrays = {p: view.values(p) for p, _spec in view.value_keys() if p.startswith("actions/")}
        return {"id": ref.id, "metadata": metadata, "samples": stage.sample_actions(arrays)}


def parse_ratios(text: str | None, default: dict[str, float]) -> dict[str, float]:
    if not text:
        return {k: float(default.get(k, 0.0)) for k in stage.SPLITS}
    out = {k: 0.0 for k in stage.SPLITS}
    for part in text.split(","):
        name, sep, value = part.strip().partition("=")
        if not sep or name not in stage.SPLITS:
            raise UsageError(f"--ratios: {part.strip()!r} should be NAME=NUMBER with NAME train, val or test")
        try:
            out[name] = float(value)
        except ValueError:
            raise UsageError(f"--ratios: {name}={value!r} is not a number") from None
        if not 0 <= out[name] <= 1:
            raise UsageError(f"--ratios: {name} must be between 0 and 1, got {value}")
    if abs(sum(out.values()) - 1.0) > 1e-6:
        raise UsageError(f"--ratios must add up to 1, they add up to {sum(out.values()):g}")
    return out


def make_policy(
    contract: Contract, seed: int | None, ratios: str | None, group_by: str | None, stratify_by: str | None
) -> stage.Policy:
    s = contract.split or {}
    strat = (
        tuple(x.strip() for x in stratify_by.split(",") if x.strip())
        if stratify_by is not None
        else tuple(s.get("stratify_by", ()))
    )
    return stage.Policy(
        ratios=parse_ratios(ratios, s.get("ratios") or {"train": 0.8, "val": 0.1, "test": 0.1}),
        stratify_by=strat,
        group_by=(group_by or None) if group_by is not None else s.get("group_by"),
        holdout={k: tuple(v) for k, v in (s.get("holdout") or {}).items()},
        seed=int(s.get("seed", 0)) if seed is None else seed,
    )


def previous_splits(inp: Input, extra: Path | None) -> tuple[dict[str, str], str | None]:
    """Assignments to keep: --previous (a version or a splits.json), else the lineage's nearest splits.json."""
    if extra is not None:
        path = Path(extra) / "splits.json" if Path(extra).is_dir() else Path(extra)
        if not os.path.lexists(path):
            raise UsageError(f"--previous {extra}: no splits.json there")
        text = read_named_text(path, SIDECAR_LIMIT, option="--previous", hint="a version folder or its splits.json")
        return _read_splits(text.encode("utf-8"), path), str(extra)
    if inp.manifest is None:
        return {}, None
    root, hops = inp.root, 0
    manifest: dict[str, Any] | None = inp.manifest
    while manifest is not None and hops < 1000:
        if os.path.lexists(root / "splits.json") and "splits.json" in manifest.get("sidecars", {}):
            return _read_splits(read_sidecar(root, "splits.json"), root / "splits.json"), "lineage"
        parent = manifest.get("parent")
        if not parent:
            break
        root = (root / parent["path"]).resolve()
        manifest = read_manifest(root) if (root / MANIFEST).is_file() else None
        hops += 1
    return {}, None


def _read_splits(data: bytes, path: Path) -> dict[str, str]:
    try:
        doc = json.loads(data)
        episodes = doc["episodes"]
        if not isinstance(episodes, dict) or not all(v in stage.SPLITS for v in episodes.values()):
            raise ValueError("episodes must map ids to train, val or test")
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path} is not a democli splits.json: {exc}") from None
    return dict(episodes)


def same_episodes_plan(inp: Input, keep: set[str] | None = None) -> tuple[list[dict[str, Any]], dict[str, Path]]:
    """The input's manifest entries (those in ``keep``, or all) and their files, linked not copied."""
    episodes, files = [], {}
    for e in inp.version["episodes"]:
        if keep is not None and e["id"] not in keep:
            continue
        episodes.append(e)
        files[e["source"]["path"]] = inp.root / e["source"]["path"]
    return episodes, files


def _annotated_success(inp: Input, episodes: list[dict[str, Any]]) -> int:
    """Where an episode has an annotation sidecar, its ``success`` as filter resolves it (an
    adjudicated or agreed label, else metadata, else the machine proposal) replaces the
    metadata's, so ``--stratify-by success`` balances the labels people checked. Returns how
    many episodes had one."""
    if inp.manifest is None or not (inp.root / "annotations").is_dir():
        return 0
    from democli.annotations.sidecar import for_filter, read
    from democli.stages.metrics import resolve_success

    count = 0
    for ep in episodes:
        doc = read(inp.root, ep["id"])
        if doc is None:
            continue
        value, _source = resolve_success(ep["metadata"], for_filter(doc))
        ep["metadata"] = {**(ep["metadata"] or {}), "success": value}
        count += 1
    return count


def split(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    seed: int | None = None,
    ratios: str | None = None,
    group_by: str | None = None,
    stratify_by: str | None = None,
    previous: Path | None = None,
    new_contract: bool = False,
    input_format: str = "auto",
    run: RunOptions | None = None,
) -> SplitResult:
    """Assign every episode of input_path to a split (DESIGN §6); with ``out``, write the version."""
    run = run or RunOptions()
    inp, resolved = open_stage(
        "split", input_path, out, contract=contract, new_contract=new_contract, run=run, input_format=input_format
    )
    policy = make_policy(resolved.contract, seed, ratios, group_by, stratify_by)
    old, old_source = previous_splits(inp, previous)
    facts = run_map(episode_facts, StageContext(str(inp.root), resolved.contract), list(inp.refs), run, failed)
    ids = [ref.id for ref in inp.refs]
    if inp.manifest is not None:
        ids = [e["id"] for e in inp.version["episodes"]]
    by_id = {f["id"]: f for f in facts}
    episodes = [{"id": i, "metadata": by_id[i].get("metadata") if i in by_id else None} for i in ids]
    annotated = _annotated_success(inp, episodes)
    result, groups, empty = stage.split_episodes(episodes, policy, old)
    doc = stage.splits_document(result, policy, __version__)
    findings = read_failures(facts, "assigned by its id alone")
    # A link left out is not assigned: the split is of the episodes that were read.
    links = outside_link_findings(inp, input_path)
    findings = sorted(findings + links, key=lambda f: f["episode"])
    findings += [emit("Q210", f"{why}; left empty", key=f"splits/{k}") for k, why in empty.items()]
    kept = sum(1 for i in result if i in old)
    report = stage_report(
        "split",
        resolved.contract,
        len(result) + len(inp.outside_links),
        findings,
        run,
        split={
            "counts": doc["counts"],
            "groups": len(groups),
            "policy": policy.to_dict(),
            "kept_from_previous": kept,
            "previous": old_source,
            "empty": sorted(empty),
            "strata": stage.strata_deviation(groups, result, policy),
            "action_distance": stage.action_distances({f["id"]: f.get("samples", {}) for f in facts}, result),
        },
    )
    if annotated:
        report["split"]["success_from_annotations"] = annotated
    res = SplitResult(report, doc)
    if out is not None:
        res.out = Path(out)
        episodes_m, files = same_episodes_plan(inp)
        sidecars: dict[str, Any] = dict(carried_sidecars(inp))
        sidecars["splits.json"] = doc
        sidecars["reports/split.json"] = report
        options = {
            "seed": policy.seed,
            "policy": policy.to_dict(),
            "previous": "given" if previous is not None else None,
        }
        plan = VersionPlan(
            "split", options, inp.version["name"], resolved, episodes_m, files, sidecars, parent_ref(inp, Path(out))
        )
        res.cleaned = write_version(Path(out), plan, run.force)
    return res
