"""normalize: mergeable per-feature statistics (docs/normalize.md).

Each episode gives a partial per feature — count, mean and M2 (parallel Welford / Chan et
al.), min, max, and a sparse fixed-width histogram for the quantiles — and the driver
merges the partials in episode-id order. Values are first shifted by a per-dimension
origin fixed before the map (the declared range's low end, else the first episode's
minimum), moments are computed per episode in two passes in float64 and merged with
Chan's formula, and the origin is added back at the end: a large offset (timestamps since
the epoch, angles near ±pi) costs no precision, because no partial mean is ever stored
at the offset's magnitude.

Quantile bound: the histogram of a dimension has bins of a fixed width ``w`` anchored at a
fixed origin; a reported quantile is the centre of the bin that holds the order statistic
at its rank (numpy's default, linear interpolation), clipped to [min, max]. It therefore
lies within ``w`` of the interval between the two order statistics numpy interpolates
between. ``w`` is recorded per dimension in stats.json. Colour images are 8-bit, so their
256-level histogram is exact (``w`` = 1/255 with each level its own bin).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from democli import __version__
from democli.checks import emit
from democli.contract import Contract
from democli.errors import UsageError
from democli.formats import Input, open_episode
from democli.formats.episode import EpisodeRef
from democli.stages.base import Outcome, Setup, Stage, StageResult, version_splits

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
HIST_BINS = 1 << 14  # bins across a declared range (or across the first episode's spread)
IMAGE_FRAMES = 8  # frames per episode, evenly spaced, that image statistics are taken over
ZERO_VARIANCE_POLICY = (
    "std is recorded as computed (0 for a dimension that never varies); "
    "a consumer divides by max(std, 1e-8) as LeRobot does, or leaves the dimension "
    "unnormalised; min_max and quantile policies likewise must not divide by a zero span"
)


@dataclass(frozen=True)
class Feature:
    path: str
    kind: str  # "vector" | "image" | "depth"
    policy: str
    origin: tuple[float, ...]  # histogram anchor per dimension
    width: tuple[float, ...]  # histogram bin width per dimension


def plan_feature(
    path: str, kind: str, policy: str, rng: tuple[float, float] | None, first: np.ndarray | None, dims: int
) -> Feature:
    """Fix the histogram grid before the map so every worker bins alike.

    A declared range gives HIST_BINS bins across it; otherwise the first episode (in id
    order) sets the scale: HIST_BINS bins across its spread, with a floor for a constant one.
    """
    if kind == "image":
        return Feature(path, kind, policy, (0.0,) * dims, (1.0 / 255.0,) * dims)
    if kind == "depth" and first is not None and first.dtype.kind in "ui":
        return Feature(path, kind, policy, (0.0,) * dims, (1.0,) * dims)
    if rng is not None:
        lo, hi = rng
        return Feature(path, kind, policy, (float(lo),) * dims, ((hi - lo) / HIST_BINS,) * dims)
    if first is None or first.size == 0:
        return Feature(path, kind, policy, (0.0,) * dims, (1e-6,) * dims)
    x = first.reshape(len(first), -1).astype(np.float64)
    finite = np.where(np.isfinite(x), x, np.nan)
    lo = np.nan_to_num(np.nanmin(finite, axis=0))
    hi = np.nan_to_num(np.nanmax(finite, axis=0))
    width = np.maximum((hi - lo) / HIST_BINS, np.maximum(np.abs(lo) * 1e-9, 1e-9))
    return Feature(path, kind, policy, tuple(lo.tolist()), tuple(width.tolist()))


def _moments(x: np.ndarray, raw: np.ndarray | None = None) -> dict[str, Any]:
    """count, mean, M2 per column of a (N, D) float64 array, in two passes; min and max of
    ``raw`` (the unshifted values, so the extremes are the data's own numbers, bit for bit)."""
    raw = x if raw is None else raw
    n = x.shape[0]
    mean = x.mean(axis=0)
    d = x - mean
    return {
        "n": int(n),
        "mean": mean.tolist(),
        "m2": np.einsum("ij,ij->j", d, d).tolist(),
        "min": raw.min(axis=0).tolist(),
        "max": raw.max(axis=0).tolist(),
    }


def vector_partial(feature: Feature, arr: np.ndarray) -> dict[str, Any] | None:
    """The partial of a (T, ...) numeric array: finite frames only (NaN is V101's business)."""
    x = arr.reshape(len(arr), -1).astype(np.float64, copy=False)
    x = x[np.isfinite(x).all(axis=1)]
    if x.shape[0] == 0:
        return None
    origin, width = np.asarray(feature.origin), np.asarray(feature.width)
    if x.shape[1] != origin.size:
        return None  # a wrongly shaped key is S102's business
    shifted = x - origin
    out = _moments(shifted, x)
    out["hist"] = _column_counts(np.floor(shifted / width).astype(np.int64))
    return out


def _column_counts(bins: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(dim, bin, count) of every occupied bin of a (N, D) array, sorted by dim then bin.

    One flat triple instead of a list per dimension: the driver adds it to its dense
    histogram in a handful of numpy calls, whatever the number of dimensions.
    """
    runs = np.sort(bins.T, axis=1)  # (D, N)
    dims, n = runs.shape
    start = np.ones(runs.shape, dtype=bool)
    start[:, 1:] = runs[:, 1:] != runs[:, :-1]  # every row opens a run, so no run spans two dims
    pos = np.flatnonzero(start)
    counts = np.diff(np.append(pos, dims * n))
    return pos // n, runs.ravel()[pos], counts.astype(np.int64)


def image_partial(feature: Feature, episode, path: str, frames: int) -> dict[str, Any] | None:
    """Per-channel partial over IMAGE_FRAMES evenly spaced frames, scaled to [0, 1] for uint8."""
    if frames == 0:
        return None
    idx = np.unique(np.linspace(0, frames - 1, min(IMAGE_FRAMES, frames)).round().astype(int))
    sample = np.stack([np.asarray(episode.read_slice(path, int(i), int(i) + 1))[0] for i in idx])
    if sample.ndim == 3:  # depth (T, H, W): one channel
        sample = sample[..., None]
    channels = sample.shape[-1]
    raw = sample.reshape(-1, channels)
    if feature.kind == "image" and raw.dtype == np.uint8:
        # 256 levels: the per-channel level counts give every moment exactly, without a float copy.
        counts = np.stack([np.bincount(raw[:, c], minlength=256) for c in range(channels)]).astype(np.float64)
        levels = np.arange(256) / 255.0
        n = counts[0].sum()
        mean = counts @ levels / n
        m2 = np.array([counts[c] @ (levels - mean[c]) ** 2 for c in range(channels)])
        present = counts > 0
        out = {
            "n": int(n),
            "mean": mean.tolist(),
            "m2": m2.tolist(),
            "min": [float(levels[np.argmax(p)]) for p in present],
            "max": [float(levels[255 - np.argmax(p[::-1])]) for p in present],
            "hist": _level_counts(counts),
        }
        return out
    return vector_partial(feature, raw)


def _level_counts(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (dim, bin, count) triple of a (C, 256) table of level counts, empty levels left out."""
    dims, levels = np.nonzero(counts)
    return dims.astype(np.int64), levels.astype(np.int64), counts[dims, levels].astype(np.int64)


WINDOW_CAP = 4 * HIST_BINS  # dense bins per dimension at most; bins beyond go to a sparse overflow


class Histogram:
    """Integer counts of (dimension, bin) pairs: a dense window plus a sparse overflow.

    Bins near the grid's origin (every bin of in-range data) are counted in a dense
    (D, span) int64 array, so adding an episode is a few numpy calls; a bin too far out to
    widen the window within WINDOW_CAP (a wild outlier) goes to the overflow, merged by
    sorting. Counts are integers, so the totals, and every quantile, do not depend on the
    order partials arrive in or on which bins were dense.
    """

    def __init__(self, dims: int):
        self.dims = dims
        self.base = 0
        self.dense: np.ndarray | None = None  # (dims, span); column j counts bin base + j
        self.overflow: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._overflow_size = 0

    def add(self, dims: np.ndarray, keys: np.ndarray, counts: np.ndarray) -> None:
        dims, keys, counts = (np.asarray(a, dtype=np.int64) for a in (dims, keys, counts))
        if keys.size == 0:
            return
        lo, hi = int(keys.min()), int(keys.max())
        if self.dense is None or lo < self.base or hi >= self.base + self.dense.shape[1]:
            self._widen(lo, hi)
        assert self.dense is not None
        span = self.dense.shape[1]
        inside = (keys >= self.base) & (keys < self.base + span)
        if not inside.all():
            out = ~inside
            self._spill(dims[out], keys[out], counts[out])
            dims, keys, counts = dims[inside], keys[inside], counts[inside]
        np.add.at(self.dense.reshape(-1), dims * span + (keys - self.base), counts)

    def _widen(self, lo: int, hi: int) -> None:
        if self.dense is not None:
            lo, hi = min(lo, self.base), max(hi, self.base + self.dense.shape[1] - 1)
        need = hi - lo + 1
        if need > WINDOW_CAP:
            if self.dense is None:  # the first episode alone is wider: start the window at its low end
                self.base, self.dense = lo, np.zeros((self.dims, WINDOW_CAP), dtype=np.int64)
            return
        pad = min((WINDOW_CAP - need) // 2, need // 2 + 64)  # room to grow without copying each time
        base, dense = lo - pad, np.zeros((self.dims, need + 2 * pad), dtype=np.int64)
        if self.dense is not None:
            at = self.base - base
            dense[:, at : at + self.dense.shape[1]] = self.dense
        self.base, self.dense = base, dense

    def _spill(self, dims: np.ndarray, keys: np.ndarray, counts: np.ndarray) -> None:
        self.overflow.append((dims, keys, counts))
        self._overflow_size += keys.size
        if len(self.overflow) > 1 and self._overflow_size > 4 * WINDOW_CAP:
            self.overflow = [_merge_pairs(self.overflow)]
            self._overflow_size = self.overflow[0][1].size

    def occupied(self, d: int) -> tuple[np.ndarray, np.ndarray]:
        """(bins, counts) of dimension d, ascending by bin, empty bins left out."""
        keys, counts = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        if self.dense is not None:
            nz = np.flatnonzero(self.dense[d])
            keys, counts = nz + self.base, self.dense[d, nz]
        if self.overflow:
            pieces = [(np.zeros(keys.size, dtype=np.int64), keys, counts)]
            for dims, more, n in self.overflow:
                mine = dims == d
                pieces.append((np.zeros(int(mine.sum()), dtype=np.int64), more[mine], n[mine]))
            _, keys, counts = _merge_pairs(pieces)
        return keys, counts


def _merge_pairs(pieces: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sum the counts of equal (dim, bin) pairs; the result is sorted by dim, then bin."""
    dims = np.concatenate([p[0] for p in pieces])
    keys = np.concatenate([p[1] for p in pieces])
    counts = np.concatenate([p[2] for p in pieces])
    order = np.lexsort((keys, dims))
    dims, keys, counts = dims[order], keys[order], counts[order]
    if keys.size == 0:
        return dims, keys, counts
    start = np.ones(keys.size, dtype=bool)
    start[1:] = (keys[1:] != keys[:-1]) | (dims[1:] != dims[:-1])
    at = np.flatnonzero(start)
    return dims[at], keys[at], np.add.reduceat(counts, at)


class Accumulator:
    """Merges partials of one feature, in the order given (the driver gives episode-id order)."""

    def __init__(self, feature: Feature):
        self.feature = feature
        self.n = 0
        self.mean: np.ndarray | None = None
        self.m2: np.ndarray | None = None
        self.min: np.ndarray | None = None
        self.max: np.ndarray | None = None
        self.hist: Histogram | None = None

    def add(self, p: dict[str, Any] | None) -> None:
        if not p or p["n"] == 0:
            return
        mean, m2 = np.asarray(p["mean"]), np.asarray(p["m2"])
        if self.mean is None:
            self.n, self.mean, self.m2 = p["n"], mean, m2
            self.min, self.max = np.asarray(p["min"]), np.asarray(p["max"])
            self.hist = Histogram(mean.size)
        elif mean.shape != self.mean.shape:
            return  # a wrongly shaped key is S102's business
        else:
            n = self.n + p["n"]
            delta = mean - self.mean
            self.mean = self.mean + delta * (p["n"] / n)
            self.m2 = self.m2 + m2 + delta * delta * (self.n * p["n"] / n)
            self.n = n
            self.min = np.minimum(self.min, p["min"])
            self.max = np.maximum(self.max, p["max"])
        assert self.hist is not None
        self.hist.add(*p["hist"])

    def quantile(self, d: int, q: float, occupied: tuple[np.ndarray, np.ndarray] | None = None) -> float:
        assert self.hist is not None
        keys, counts = occupied if occupied is not None else self.hist.occupied(d)
        seen_upto = np.cumsum(counts)
        rank = q * (self.n - 1)
        target = math.floor(rank)
        i = int(np.searchsorted(seen_upto, target, side="right"))  # the first bin whose running count passes target
        if i == keys.size:
            return float(self.max[d])
        k, seen = int(keys[i]), int(seen_upto[i])
        if self.feature.kind == "image" and self.feature.width[d] == 1.0 / 255.0:
            centre = k / 255.0
            if rank > target:  # numpy interpolates toward the next order statistic
                nxt = k if seen > target + 1 else (int(keys[i + 1]) if i + 1 < keys.size else k)
                centre += (rank - target) * (nxt - k) / 255.0
            return float(centre)
        centre = (k + 0.5) * self.feature.width[d] + self.feature.origin[d]
        return float(min(max(centre, self.min[d]), self.max[d]))

    def result(self) -> dict[str, Any] | None:
        if self.mean is None or self.hist is None:
            return None
        std = np.sqrt(np.maximum(self.m2 / self.n, 0.0))
        # The origin comes back with one rounding, which can put the mean an ulp outside the
        # data: clip it into [min, max] (the data's own extremes), and a dimension whose values
        # are all identical gets that value as its mean and exactly 0 as its std.
        mean = np.clip(self.mean + np.asarray(self.feature.origin), self.min, self.max)
        constant = self.max == self.min
        mean[constant] = self.min[constant]
        std[constant] = 0.0
        dims = len(self.mean)
        out = {
            "count": [int(self.n)],
            "mean": mean.tolist(),
            "std": std.tolist(),
            "min": self.min.tolist(),
            "max": self.max.tolist(),
        }
        occupied = [self.hist.occupied(d) for d in range(dims)]
        for name, q in QUANTILES.items():
            out[name] = [self.quantile(d, q, occupied[d]) for d in range(dims)]
        if self.feature.kind in ("image", "depth"):
            for k in ("mean", "std", "min", "max", *QUANTILES):
                out[k] = [[[v]] for v in out[k]]  # (C, 1, 1): broadcasts over H, W as LeRobot's
        return out


def zero_variance(acc: Accumulator) -> list[int]:
    if acc.m2 is None:
        return []
    return [int(d) for d in np.flatnonzero(acc.max == acc.min)]


# -- the stage ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class NormalizeContext:
    root: str
    features: tuple[Feature, ...]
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
                out[f.path] = image_partial(f, episode, f.path, info.frames)
            else:
                arr = np.asarray(episode.read(f.path))
                if arr.dtype.kind in "fiub":
                    out[f.path] = vector_partial(f, arr)
        return {"id": ref.id, "partials": out}


def train_ids(inp: Input, all_episodes: bool) -> tuple[list[str], str]:
    ids = [ref.id for ref in inp.refs]
    if all_episodes:
        return ids, "all"
    splits = version_splits(
        inp,
        "statistics are computed on the train split only",
        "run democli split first, or pass --all-episodes to use every episode",
    )
    train = [i for i in ids if splits.get(i) == "train"]
    if not train:
        raise UsageError(
            f"{inp.root / 'splits.json'} puts no episode of {inp.root} in train; nothing to compute statistics on"
        )
    return train, "train"


def plan_features(inp: Input, contract: Contract, first: EpisodeRef) -> list[Feature]:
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
            plans.append(plan_feature(path, kind, policy, spec.range if kind == "vector" else None, sample, dims))
    return plans


@dataclass
class NormalizeResult(StageResult):
    report: dict[str, Any]
    stats: dict[str, Any]
    out: Path | None = None
    cleaned: list[Path] = field(default_factory=list)


class NormalizeStage(Stage[NormalizeResult]):
    """Train-only statistics of every normalised feature (DESIGN §6); with -o, stats.json in a new version."""

    name = "normalize"
    unread = "left out of the statistics"
    map = episode_partials

    def __init__(self, all_episodes: bool = False) -> None:
        self.all_episodes = all_episodes

    def prepare(self, setup: Setup) -> None:
        inp = setup.inp
        ids, self.which = train_ids(inp, self.all_episodes)
        wanted = set(ids)
        refs = [ref for ref in inp.refs if ref.id in wanted]
        self.features = plan_features(inp, setup.contract, refs[0])
        self.refs = sorted(refs, key=lambda ref: ref.id)

    def items(self, setup: Setup) -> list[Any]:
        return self.refs

    def context(self, setup: Setup) -> NormalizeContext:
        return NormalizeContext(str(setup.inp.root), tuple(self.features), setup.contract)

    def reduce(self, setup: Setup, results: Iterable[dict[str, Any]]) -> Outcome:
        features, which = self.features, self.which
        accs = {f.path: Accumulator(f) for f in features}
        # Partials are folded in episode-id order as they arrive, never all held at once.
        for r in results:
            for path, p in r.get("partials", {}).items():
                accs[path].add(p)
        feats: dict[str, Any] = {}
        zero: dict[str, list[int]] = {}
        findings = []
        for f in features:
            res = accs[f.path].result()
            if res is None:
                continue
            res["policy"] = f.policy
            feats[f.path] = res
            dims = zero_variance(accs[f.path])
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
            "episode_count": len(self.refs),
            "features": feats,
            "quantiles": {
                "method": "fixed-width sparse histogram",
                "bound": "each quantile lies within bin_width of the interval between the two order statistics "
                "that numpy.quantile (linear) interpolates between; colour images are exact",
                "bin_width": {f.path: list(f.width) for f in features if f.path in feats},
            },
            "images": {
                "frames_per_episode": IMAGE_FRAMES,
                "sampling": "evenly spaced, first and last included",
                "scale": "uint8 colour divided by 255; depth in its own units",
            },
            "zero_variance": zero,
            "zero_variance_policy": ZERO_VARIANCE_POLICY,
        }
        # Dataset-level findings first, then each episode's; a link left out of a raw folder is
        # named, never dropped without a word (F108).
        return Outcome(
            len(self.refs) + len(setup.inp.outside_links),
            findings + setup.unread,
            sections={"normalize": {"episodes": which, "features": sorted(feats), "zero_variance": zero}},
            sidecars={"stats.json": stats},
            options={"all_episodes": self.all_episodes},
            extra={"stats": stats},
        )

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> NormalizeResult:
        return NormalizeResult(report, outcome.extra["stats"])
