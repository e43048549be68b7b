"""split: groups to train / val / test, leak-free and sticky (docs/split.md).

Pure functions of per-episode facts (id, metadata, a few action samples) and a policy, and
the stage (``SplitStage``) that maps ``episode_facts`` over a version and reduces them.
The unit is the group (``group_by``, e.g. a session): a group never straddles splits.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from democli import __version__
from democli.checks import emit
from democli.contract import Contract
from democli.errors import UsageError
from democli.formats import Input
from democli.formats.episode import EpisodeRef
from democli.safepath import read_named_text
from democli.stages.base import SPLITS, Outcome, Setup, Stage, StageContext, StageResult, episode_view, parse_splits
from democli.version import MANIFEST, SIDECAR_LIMIT, read_manifest, read_sidecar

UNKNOWN = "(unknown)"  # the stratum of episodes without the field: success null is unknown, not a value
ACTION_SAMPLES = 50  # frames per episode, evenly spaced, kept for the distribution distance


@dataclass(frozen=True)
class Policy:
    ratios: dict[str, float]
    stratify_by: tuple[str, ...] = ()
    group_by: str | None = None
    holdout: dict[str, tuple] = field(default_factory=dict)
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "ratios": {k: self.ratios.get(k, 0.0) for k in SPLITS},
            "stratify_by": list(self.stratify_by),
            "group_by": self.group_by,
            "holdout": {k: list(v) for k, v in sorted(self.holdout.items())},
            "seed": self.seed,
        }


def _value(metadata: dict | None, name: str) -> Any:
    return None if not metadata else metadata.get(name)


def _text(value: Any) -> str:
    return json.dumps(value, sort_keys=True) if not isinstance(value, str) else value


def _stratum_text(value: Any) -> str:
    """A stratum's value as text; a missing one (no field, or null) is unknown, never "null"."""
    return UNKNOWN if value is None else _text(value)


def _key(seed: int, name: str) -> str:
    """A seeded shuffle key: the order depends on the seed and the name, never on the listing."""
    return hashlib.sha256(f"{seed}\x00{name}".encode()).hexdigest()


@dataclass
class Group:
    name: str
    episodes: list[str]
    stratum: str
    holdout: bool
    fixed: str | None = None  # the split it already has (sticky) or must have (holdout)


def build_groups(episodes: list[dict[str, Any]], policy: Policy, previous: dict[str, str]) -> list[Group]:
    """``episodes``: [{"id", "metadata"}]. Groups sorted by name, each with its majority stratum."""
    seen: set[str] = set()
    members: dict[str, list[dict]] = {}
    for ep in episodes:
        if ep["id"] in seen:
            raise UsageError(
                f"episode id {ep['id']!r} appears twice in the input",
                hint="episode ids must be unique; fix the manifest (democli verify)",
            )
        seen.add(ep["id"])
        g = _value(ep["metadata"], policy.group_by) if policy.group_by else None
        # An episode without a group value is a group of its own: it cannot leak into another.
        name = f"{policy.group_by}={_text(g)}" if g is not None else f"episode={ep['id']}"
        members.setdefault(name, []).append(ep)
    groups = []
    for name in sorted(members):
        eps = sorted(members[name], key=lambda e: e["id"])
        strata = Counter(
            "|".join(f"{k}={_stratum_text(_value(e['metadata'], k))}" for k in policy.stratify_by) for e in eps
        )
        top = max(strata.values())
        stratum = min(s for s, c in strata.items() if c == top)
        held = any(_value(e["metadata"], k) in values for e in eps for k, values in policy.holdout.items())
        old = Counter(previous[e["id"]] for e in eps if e["id"] in previous)
        fixed = None
        if old:
            most = max(old.values())
            fixed = min((s for s, c in old.items() if c == most), key=SPLITS.index)
        elif held:
            fixed = "test"
        groups.append(Group(name, [e["id"] for e in eps], stratum, held, fixed))
    return groups


def assign(groups: list[Group], policy: Policy) -> dict[str, str]:
    """Group name -> split: fixed groups first, then per-stratum floors, then remainders overall.

    Phase 1 gives each stratum's groups (in seeded order) to the split with the largest
    deficit against the stratum's target, as long as the group fits in it; phase 2 gives
    the groups left over in every stratum to the split with the largest deficit overall.
    No split passes its overall target before phase 2, so each ends within about one
    group of its share.
    """
    ratios = {k: policy.ratios.get(k, 0.0) for k in SPLITS}
    total = sum(len(g.episodes) for g in groups)
    stratum_size = Counter()
    for g in groups:
        stratum_size[g.stratum] += len(g.episodes)
    overall = Counter()
    per_stratum: dict[str, Counter] = {s: Counter() for s in stratum_size}
    out: dict[str, str] = {}

    def give(g: Group, split: str) -> None:
        out[g.name] = split
        overall[split] += len(g.episodes)
        per_stratum[g.stratum][split] += len(g.episodes)

    for g in groups:
        if g.fixed is not None:
            give(g, g.fixed)
    free = [g for g in groups if g.fixed is None]
    leftover: list[Group] = []
    for stratum in sorted(stratum_size):
        mine = sorted((g for g in free if g.stratum == stratum), key=lambda g: _key(policy.seed, g.name))
        for g in mine:
            deficit = {k: ratios[k] * stratum_size[stratum] - per_stratum[stratum][k] for k in SPLITS}
            fits = [k for k in SPLITS if ratios[k] > 0 and deficit[k] - len(g.episodes) >= -1e-9]
            if fits:
                give(g, max(fits, key=lambda k: (deficit[k], -SPLITS.index(k))))
            else:
                leftover.append(g)
    for g in sorted(leftover, key=lambda g: _key(policy.seed, g.name)):
        need = {k: ratios[k] * total - overall[k] for k in SPLITS if ratios[k] > 0}
        local = {k: ratios[k] * stratum_size[g.stratum] - per_stratum[g.stratum][k] for k in need}
        give(g, max(need, key=lambda k: (need[k], local[k], -SPLITS.index(k))))
    return out


def empty_splits(counts: dict[str, int], policy: Policy, groups: int) -> dict[str, str]:
    """Splits with a ratio above 0 and no episode -> why. An empty train is refused (statistics
    and training need it); an empty val or test is returned, for a Q210 warning."""
    unit = ("group" if groups == 1 else "groups") + (f" ({policy.group_by})" if policy.group_by else "")
    out = {}
    for k in SPLITS:
        if policy.ratios.get(k, 0.0) > 0 and counts.get(k, 0) == 0:
            why = f"split {k!r} is empty: {groups} {unit} cannot fill ratios " + ", ".join(
                f"{s} {policy.ratios.get(s, 0.0):g}" for s in SPLITS
            )
            if k == "train":
                raise UsageError(
                    why.replace("is empty", "would be empty"),
                    hint="collect more groups, or lower the holdout and the other ratios",
                )
            out[k] = why
    return out


def split_episodes(
    episodes: list[dict[str, Any]], policy: Policy, previous: dict[str, str] | None = None
) -> tuple[dict[str, str], list[Group], dict[str, str]]:
    """Episode id -> split, the groups it was decided on, and the empty splits (name -> why)."""
    previous = previous or {}
    groups = build_groups(episodes, policy, previous)
    by_group = assign(groups, policy)
    result = {eid: by_group[g.name] for g in groups for eid in g.episodes}
    counts = Counter(result.values())
    empty = empty_splits(counts, policy, len(groups))
    return dict(sorted(result.items())), groups, empty


def strata_deviation(groups: list[Group], result: dict[str, str], policy: Policy) -> dict[str, Any]:
    """Per stratum: episodes per split and each split's share minus its target ratio."""
    out: dict[str, Any] = {}
    for g in groups:
        row = out.setdefault(g.stratum, {"episodes": 0, "counts": {k: 0 for k in SPLITS}})
        for eid in g.episodes:
            row["counts"][result[eid]] += 1
            row["episodes"] += 1
    for row in out.values():
        row["deviation"] = {k: row["counts"][k] / row["episodes"] - policy.ratios.get(k, 0.0) for k in SPLITS}
    return dict(sorted(out.items()))


def sample_actions(arrays: dict[str, np.ndarray]) -> dict[str, list[list[float]]]:
    """Up to ACTION_SAMPLES evenly spaced frames of each action key, for the distance estimate."""
    out = {}
    for path, arr in sorted(arrays.items()):
        if arr is None or len(arr) == 0 or not np.isfinite(arr).all():
            continue
        idx = np.unique(np.linspace(0, len(arr) - 1, min(ACTION_SAMPLES, len(arr))).round().astype(int))
        out[path] = arr[idx].tolist()
    return out


def wasserstein_1d(a: np.ndarray, b: np.ndarray) -> float:
    """Earth mover's distance between two empirical 1-D distributions: the area between their CDFs."""
    if a.size == 0 or b.size == 0:
        return float("nan")
    a, b = np.sort(a), np.sort(b)
    xs = np.concatenate([a, b])
    xs.sort(kind="mergesort")
    fa = np.searchsorted(a, xs[:-1], side="right") / a.size
    fb = np.searchsorted(b, xs[:-1], side="right") / b.size
    return float(np.sum(np.abs(fa - fb) * np.diff(xs)))


def action_distances(samples: dict[str, dict[str, list]], result: dict[str, str]) -> dict[str, Any]:
    """Per key and dimension, the EMD between each split's sampled actions and train's; the largest."""
    pooled: dict[str, dict[str, list]] = {}
    for eid in sorted(samples):
        split = result.get(eid)
        for path, rows in samples[eid].items():
            pooled.setdefault(path, {k: [] for k in SPLITS})[split].extend(rows)
    out: dict[str, Any] = {}
    largest = None
    for path in sorted(pooled):
        arrays = {k: np.asarray(v, dtype=np.float64) for k, v in pooled[path].items()}
        train = arrays["train"]
        for k in ("val", "test"):
            other = arrays[k]
            if train.size == 0 or other.size == 0:
                continue
            dists = [wasserstein_1d(train[:, d], other[:, d]) for d in range(train.shape[1])]
            out.setdefault(path, {})[k] = dists
            d = int(np.argmax(dists))
            if largest is None or dists[d] > largest["distance"]:
                largest = {"key": path, "split": k, "dimension": d, "distance": dists[d]}
    return {"per_key": out, "largest": largest, "samples_per_episode": ACTION_SAMPLES}


def splits_document(result: dict[str, str], policy: Policy, version: str) -> dict[str, Any]:
    counts = Counter(result.values())
    from democli.report import REPORT_SCHEMA

    return {
        "schema": REPORT_SCHEMA,
        "democli": version,
        "seed": policy.seed,
        "policy": policy.to_dict(),
        "episodes": dict(sorted(result.items())),
        "counts": {k: counts.get(k, 0) for k in SPLITS},
    }


# -- the stage ---------------------------------------------------------------------------------


def episode_facts(ctx: StageContext, ref: EpisodeRef) -> dict[str, Any]:
    """Metadata and a few action frames of one episode (runs in a worker)."""
    with episode_view(ctx, ref) as view:
        metadata, _ = view.metadata
        arrays = {p: view.values(p) for p, _spec in view.value_keys() if p.startswith("actions/")}
        return {"id": ref.id, "metadata": metadata, "samples": sample_actions(arrays)}


def parse_ratios(text: str | None, default: dict[str, float]) -> dict[str, float]:
    if not text:
        return {k: float(default.get(k, 0.0)) for k in SPLITS}
    out = {k: 0.0 for k in SPLITS}
    for part in text.split(","):
        name, sep, value = part.strip().partition("=")
        if not sep or name not in SPLITS:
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
) -> Policy:
    s = contract.split or {}
    strat = (
        tuple(x.strip() for x in stratify_by.split(",") if x.strip())
        if stratify_by is not None
        else tuple(s.get("stratify_by", ()))
    )
    return Policy(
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
        return parse_splits(text.encode("utf-8"), path), str(extra)
    if inp.manifest is None:
        return {}, None
    root, hops = inp.root, 0
    manifest: dict[str, Any] | None = inp.manifest
    while manifest is not None and hops < 1000:
        if os.path.lexists(root / "splits.json") and "splits.json" in manifest.get("sidecars", {}):
            return parse_splits(read_sidecar(root, "splits.json"), root / "splits.json"), "lineage"
        parent = manifest.get("parent")
        if not parent:
            break
        root = (root / parent["path"]).resolve()
        manifest = read_manifest(root) if (root / MANIFEST).is_file() else None
        hops += 1
    return {}, None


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


@dataclass
class SplitResult(StageResult):
    report: dict[str, Any]
    splits: dict[str, Any]
    out: Path | None = None
    cleaned: list[Path] = field(default_factory=list)


class SplitStage(Stage[SplitResult]):
    """Every episode to train / val / test (DESIGN §6); with -o, splits.json in a new version."""

    name = "split"
    unread = "assigned by its id alone"
    map = episode_facts

    def __init__(
        self,
        seed: int | None = None,
        ratios: str | None = None,
        group_by: str | None = None,
        stratify_by: str | None = None,
        previous: Path | None = None,
    ) -> None:
        self.seed, self.ratios, self.group_by, self.stratify_by = seed, ratios, group_by, stratify_by
        self.previous = previous

    def prepare(self, setup: Setup) -> None:
        self.policy = make_policy(setup.contract, self.seed, self.ratios, self.group_by, self.stratify_by)
        self.old, self.old_source = previous_splits(setup.inp, self.previous)

    def context(self, setup: Setup) -> StageContext:
        return StageContext(str(setup.inp.root), setup.contract)

    def reduce(self, setup: Setup, results: Iterable[dict[str, Any]]) -> Outcome:
        inp, policy, old = setup.inp, self.policy, self.old
        facts = list(results)
        ids = [ref.id for ref in inp.refs]
        if inp.manifest is not None:
            ids = [e["id"] for e in inp.version["episodes"]]
        by_id = {f["id"]: f for f in facts}
        episodes = [{"id": i, "metadata": by_id[i].get("metadata") if i in by_id else None} for i in ids]
        annotated = _annotated_success(inp, episodes)
        result, groups, empty = split_episodes(episodes, policy, old)
        doc = splits_document(result, policy, __version__)
        # A link left out is not assigned: the split is of the episodes that were read.
        findings = list(setup.unread)
        findings += [emit("Q210", f"{why}; left empty", key=f"splits/{k}") for k, why in empty.items()]
        section: dict[str, Any] = {
            "counts": doc["counts"],
            "groups": len(groups),
            "policy": policy.to_dict(),
            "kept_from_previous": sum(1 for i in result if i in old),
            "previous": self.old_source,
            "empty": sorted(empty),
            "strata": strata_deviation(groups, result, policy),
            "action_distance": action_distances({f["id"]: f.get("samples", {}) for f in facts}, result),
        }
        if annotated:
            section["success_from_annotations"] = annotated
        return Outcome(
            len(result) + len(inp.outside_links),
            findings,
            sections={"split": section},
            sidecars={"splits.json": doc},
            options={
                "seed": policy.seed,
                "policy": policy.to_dict(),
                "previous": "given" if self.previous is not None else None,
            },
            extra={"splits": doc},
        )

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> SplitResult:
        return SplitResult(report, outcome.extra["splits"])
