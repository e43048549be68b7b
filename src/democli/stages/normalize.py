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
from dataclasses import dataclass
from typing import Any

import numpy as np

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
HIST_BINS = 1 << 14   # bins across a declared range (or across the first episode's spread)
IMAGE_FRAMES = 8      # frames per episode, evenly spaced, that image statistics are taken over
ZERO_VARIANCE_POLICY = ("std is recorded as computed (0 for a dimension that never varies); "
                        "a consumer divides by max(std, 1e-8) as LeRobot does, or leaves the dimension "
                        "unnormalised; min_max and quantile policies likewise must not divide by a zero span")


@dataclass(frozen=True)
class Feature:
    path: str
    kind: str                    # "vector" | "image" | "depth"
    policy: str
    origin: tuple[float, ...]    # histogram anchor per dimension
    width: tuple[float, ...]     # histogram bin width per dimension


def plan_feature(path: str, kind: str, policy: str, rng: tuple[float, float] | None,
                 first: np.ndarray | None, dims: int) -> Feature:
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


def _moments(x: np.ndarray) -> dict[str, Any]:
    """count, mean, M2, min, max per column of a (N, D) float64 array, in two passes."""
    n = x.shape[0]
    mean = x.mean(axis=0)
    d = x - mean
    return {"n": int(n), "mean": mean.tolist(), "m2": np.einsum("ij,ij->j", d, d).tolist(),
            "min": x.min(axis=0).tolist(), "max": x.max(axis=0).tolist()}


def vector_partial(feature: Feature, arr: np.ndarray) -> dict[str, Any] | None:
    """The partial of a (T, ...) numeric array: finite frames only (NaN is V101's business)."""
    x = arr.reshape(len(arr), -1).astype(np.float64, copy=False)
    x = x[np.isfinite(x).all(axis=1)]
    if x.shape[0] == 0:
        return None
    origin, width = np.asarray(feature.origin), np.asarray(feature.width)
    if x.shape[1] != origin.size:
        return None  # a wrongly shaped key is S102's business
    x = x - origin
    out = _moments(x)
    bins = np.floor(x / width).astype(np.int64)
    hist = []
    for d in range(x.shape[1]):
        keys, counts = np.unique(bins[:, d], return_counts=True)
        hist.append([keys.tolist(), counts.tolist()])
    out["hist"] = hist
    return out


def image_partial(feature: Feature, episode, path: str, frames: int) -> dict[str, Any] | None:
    """Per-channel partial over IMAGE_FRAMES evenly spaced frames, scaled to [0, 1] for uint8."""
    if frames == 0:
        return None
    idx = np.unique(np.linspace(0, frames - 1, min(IMAGE_FRAMES, frames)).round().astype(int))
    sample = np.stack([np.asarray(episode.read_slice(path, int(i), int(i) + 1))[0] for i in idx])
    if sample.ndim == 3:          # depth (T, H, W): one channel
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
        out = {"n": int(n), "mean": mean.tolist(), "m2": m2.tolist(),
               "min": [float(levels[np.argmax(p)]) for p in present],
               "max": [float(levels[255 - np.argmax(p[::-1])]) for p in present],
               "hist": [[list(range(256)), counts[c].astype(np.int64).tolist()] for c in range(channels)]}
        return _sparse(out)
    return vector_partial(feature, raw)


def _sparse(partial: dict[str, Any]) -> dict[str, Any]:
    partial["hist"] = [[[k for k, c in zip(keys, counts) if c], [c for c in counts if c]]
                       for keys, counts in partial["hist"]]
    return partial


class Accumulator:
    """Merges partials of one feature, in the order given (the driver gives episode-id order)."""

    def __init__(self, feature: Feature):
        self.feature = feature
        self.n = 0
        self.mean: np.ndarray | None = None
        self.m2: np.ndarray | None = None
        self.min: np.ndarray | None = None
        self.max: np.ndarray | None = None
        self.hist: list[dict[int, int]] = []

    def add(self, p: dict[str, Any] | None) -> None:
        if not p or p["n"] == 0:
            return
        mean, m2 = np.asarray(p["mean"]), np.asarray(p["m2"])
        if self.mean is None:
            self.n, self.mean, self.m2 = p["n"], mean, m2
            self.min, self.max = np.asarray(p["min"]), np.asarray(p["max"])
            self.hist = [dict() for _ in p["hist"]]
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
        for h, (keys, counts) in zip(self.hist, p["hist"]):
            for k, c in zip(keys, counts):
                h[k] = h.get(k, 0) + c

    def quantile(self, d: int, q: float) -> float:
        items = sorted(self.hist[d].items())
        rank = q * (self.n - 1)
        target = math.floor(rank)
        seen = 0
        for k, c in items:
            seen += c
            if seen > target:
                if self.feature.kind == "image" and self.feature.width[d] == 1.0 / 255.0:
                    centre = k / 255.0
                    if rank > target:  # numpy interpolates toward the next order statistic
                        nxt = k if seen > target + 1 else _next_key(items, k)
                        centre += (rank - target) * (nxt - k) / 255.0
                    return float(centre)
                centre = (k + 0.5) * self.feature.width[d]
                return float(min(max(centre, self.min[d]), self.max[d]) + self.feature.origin[d])
        return float(self.max[d] + self.feature.origin[d])

    def result(self) -> dict[str, Any] | None:
        if self.mean is None:
            return None
        std = np.sqrt(np.maximum(self.m2 / self.n, 0.0))
        std[self.max == self.min] = 0.0  # identical values: rounding in the mean must not invent spread
        dims = len(self.mean)
        origin = np.asarray(self.feature.origin)
        out = {"count": [int(self.n)], "mean": (self.mean + origin).tolist(), "std": std.tolist(),
               "min": (self.min + origin).tolist(), "max": (self.max + origin).tolist()}
        for name, q in QUANTILES.items():
            out[name] = [self.quantile(d, q) for d in range(dims)]
        if self.feature.kind in ("image", "depth"):
            for k in ("mean", "std", "min", "max", *QUANTILES):
                out[k] = [[[v]] for v in out[k]]  # (C, 1, 1): broadcasts over H, W as LeRobot's
        return out


def _next_key(items: list[tuple[int, int]], k: int) -> int:
    for key, _ in items:
        if key > k:
            return key
    return k


def zero_variance(acc: Accumulator) -> list[int]:
    if acc.m2 is None:
        return []
    return [int(d) for d in np.flatnonzero(acc.max == acc.min)]
