"""normalize: train-only statistics of every normalised feature; with -o, stats.json in a new version."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from democli import __version__
from democli.contract import Contract
from democli.errors import InputError, UsageError
from democli.formats import Input, open_episode
from democli.formats.episode import EpisodeRef
from democli.checks import emit
from democli.pipeline import (
    RunOptions,
    VersionPlan,
    carried_sidecars,
    failed,
    open_stage,
    parent_ref,
    read_failures,
    run_map_ordered,
    stage_report,
    write_version,
)
from democli.pipeline.links import outside_link_findings
from democli.pipeline.split import same_episodes_plan
from democli.stages import normalize as stage
from democli.version import has_sidecar, read_sidecar


@dataclass
class NormalizeResult:
    report: dict[str, Any]
    stats: dict[str, Any]
    out: Path | None = None
    cleaned: list[Path] = field(default_factory=list)


@dataclass(frozen=True)
class NormalizeContext:
    root: str
    features: tuple[stage.Feature, ...]
    contract: Contract | None = None  # applies a foreign layout's source: mappings


def features_of(contract: Contract) -> list[tuple[str, str, str]]:
    """(path, kind, policy) of every declared key whose normalisation policy is not ``none``."""
    out = []
    for spec in sorted(contract.keys.values(), key=lambda s: s.path):
        policy = contract.normalize_keys.get(spec.name, contract.normalize_default)
        if policy == "none":
            continue
        kind = "vector"
        if spec.is_image:
            kind = "image" if len(spec.shape) == 3 and spec.shape[-1] == 3 and spec.dtype == "uint8" else "depth"
        out.append((spec.path, kind, policy))
    return out


def episode_partials(ctx: NormalizeContext, ref: EpisodeRef) -> dict[str, Any]:
    """Each feature's partial for one episode (runs in a worker; images a few frames at a time)."""
    with open_episode(Path(ctx.root), ref, ctx.contract) as episode:
        out: dict[str, Any] = {}
        for f in ctx.features:
            info = episode.arrays.get(f.path)
            if info is None or not info.shape:
                continue
            if f.kind in ("image", "depth"):
                out[f.path] = stage.image_partial(f, episode, f.path, info.frames)
            else:
                arr = np.asarray(episode.read(f.path))
                if arr.dtype.kind in "fiub":
                    out[f.path] = stage.vector_partial(f, arr)
        return {"id": ref.id, "partials": out}


def _train_ids(inp: Input, all_episodes: bool) -> tuple[list[str], str]:
    ids = [ref.id for ref in inp.refs]
    if all_episodes:
        return ids, "all"
    path = inp.root / "splits.json"
    if inp.manifest is None or not has_sidecar(inp.root, "splits.json"):
        raise UsageError(
            f"{inp.root} has no splits.json: statistics are computed on the train split only",
            hint="run democli split first, or pass --all-episodes to use every episode",
        )
    try:
        splits = json.loads(read_sidecar(inp.root, "splits.json"))["episodes"]
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path} is not a democli splits.json: {exc}") from None
    train = [i for i in ids if splits.get(i) == "train"]
    if not train:
        raise UsageError(f"{path} puts no episode of {inp.root} in train; nothing to compute statistics on")
    return train, "train"


def _plan(inp: Input, contract: Contract, first: EpisodeRef) -> list[stage.Feature]:
    plans = []
    with inp.open(first) as episode:
        for path, kind, policy in features_of(contract):
            spec = contract.keys[path]
            dims = (
                spec.shape[-1]
                if kind != "vector" and len(spec.shape) == 3
                else (1 if kind != "vector" else int(np.prod(spec.shape)))
            )
            sample = None
            if kind == "vector" and spec.range is None and path in episode.arrays:
                sample = np.asarray(episode.read(path))
            elif kind == "depth" and path in episode.arrays:
                sample = np.asarray(episode.read_slice(path, 0, 1))
            plans.append(stage.plan_feature(path, kind, policy, spec.range if kind == "vector" else None, sample, dims))
    return plans


def normalize(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    all_episodes: bool = False,
    new_contract: bool = False,
    input_format: str = "auto",
    run: RunOptions | None = None,
) -> NormalizeResult:
    """Statistics over the train episodes of input_path (DESIGN §6); with ``out``, write the version."""
    run = run or RunOptions()
    inp, resolved = open_stage(
        "normalize", input_path, out, contract=contract, new_contract=new_contract, run=run, input_format=input_format
    )
    ids, which = _train_ids(inp, all_episodes)
    wanted = set(ids)
    refs = [ref for ref in inp.refs if ref.id in wanted]
    features = _plan(inp, resolved.contract, refs[0])
    refs = sorted(refs, key=lambda ref: ref.id)
    accs = {f.path: stage.Accumulator(f) for f in features}
    findings = []
    # Partials are folded in episode-id order as they arrive, never all held at once.
    for r in run_map_ordered(
        episode_partials, NormalizeContext(str(inp.root), tuple(features), resolved.contract), refs, run, failed
    ):
        findings += read_failures([r], "left out of the statistics")
        for path, p in r.get("partials", {}).items():
            accs[path].add(p)
    feats: dict[str, Any] = {}
    zero: dict[str, list[int]] = {}
    for f in features:
        res = accs[f.path].result()
        if res is None:
            continue
        res["policy"] = f.policy
        feats[f.path] = res
        dims = stage.zero_variance(accs[f.path])
        if dims:
            zero[f.path] = dims
            findings.append(
                emit(
                    "V201",
                    key=f.path,
                    message=f"dimension {', '.join(map(str, dims))} of {f.path} never varies over "
                    f"the {which} episodes: std is 0 (see zero_variance_policy in stats.json)",
                )
            )
    from democli.report import REPORT_SCHEMA

    stats = {
        "schema": REPORT_SCHEMA,
        "democli": __version__,
        "episodes": which,
        "episode_count": len(refs),
        "features": feats,
        "quantiles": {
            "method": "fixed-width sparse histogram",
            "bound": "each quantile lies within bin_width of the interval between the two order statistics "
            "that numpy.quantile (linear) interpolates between; colour images are exact",
            "bin_width": {f.path: list(f.width) for f in features if f.path in feats},
        },
        "images": {
            "frames_per_episode": stage.IMAGE_FRAMES,
            "sampling": "evenly spaced, first and last included",
            "scale": "uint8 colour divided by 255; depth in its own units",
        },
        "zero_variance": zero,
        "zero_variance_policy": stage.ZERO_VARIANCE_POLICY,
    }
    # A link left out of a raw folder is named, never dropped without a word (F108).
    findings = sorted(
        findings + outside_link_findings(inp, input_path), key=lambda f: (f["episode"] is not None, f["episode"] or "")
    )
    report = stage_report(
        "normalize",
        resolved.contract,
        len(refs) + len(inp.outside_links),
        findings,
        run,
        normalize={"episodes": which, "features": sorted(feats), "zero_variance": zero},
    )
    result = NormalizeResult(report, stats)
    if out is not None:
        result.out = Path(out)
        episodes_m, files = same_episodes_plan(inp)
        sidecars: dict[str, Any] = dict(carried_sidecars(inp))
        sidecars["stats.json"] = stats
        sidecars["reports/normalize.json"] = report
        plan = VersionPlan(
            "normalize",
            {"all_episodes": all_episodes},
            inp.version["name"],
            resolved,
            episodes_m,
            files,
            sidecars,
            parent_ref(inp, Path(out)),
        )
        result.cleaned = write_version(Path(out), plan, run.force)
    return result
