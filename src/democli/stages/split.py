"""split: groups to train / val / test, leak-free and sticky (docs/split.md).

Pure functions of per-episode facts (id, metadata, a few action samples) and a policy.
The unit is the group (``group_by``, e.g. a session): a group never straddles splits.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from democli.errors import UsageError

SPLITS = ("train", "val", "test")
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
