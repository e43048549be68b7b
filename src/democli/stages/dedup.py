"""dedup: action fingerprints, LSH candidate pairs, banded DTW, and who is kept.

Per episode (in a worker): the action sequence (every action key, concatenated in path
order, as float64), its exact hash at a resolution, and a fixed-length signature. In the
driver: candidate pairs from locality-sensitive hashing of the signatures (never all
pairs), DTW only on the candidates, then a deterministic keep order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from democli.formats.episode import EpisodeRef

SIGNATURE_POINTS = 16      # resampled length of a signature, per action dimension
BAND = 0.1                 # Sakoe-Chiba half-width as a share of the longer sequence
# Default near-duplicate threshold on the DTW distance (mean per-step Euclidean distance of
# aligned action vectors, normalised by n + m); docs/dedup.md tells how it was chosen.
NEAR_THRESHOLD = 0.01
# LSH: TABLES tables of PROJECTIONS hashes each, bucket width WIDTH_FACTOR x the radius in
# signature space within which a near duplicate's signature lies.
TABLES = 12
PROJECTIONS = 3
WIDTH_FACTOR = 4.0
SIGNATURE_RADIUS_FACTOR = 6.0   # signature distance of a near duplicate, at most this x threshold
BUCKET_CAP = 64            # beyond this a bucket is paired along a sort, not all with all
BUCKET_WINDOW = 16


@dataclass(frozen=True)
class FingerprintContext:
    root: str
    resolution: float
    keep_sequences: bool = True


def action_sequence(episode) -> np.ndarray | None:
    """(T, D) float64 of every action key in path order, or None when there are none."""
    if "actions" in episode.arrays:
        arrays = [np.asarray(episode.read("actions"))]
    else:
        arrays = [np.asarray(episode.read(p)) for p in episode.paths("actions")]
    arrays = [a.reshape(len(a), -1).astype(np.float64) for a in arrays if a.dtype.kind in "fiub" and a.ndim >= 1]
    if not arrays or len({len(a) for a in arrays}) != 1:
        return None
    return np.concatenate(arrays, axis=1)


def exact_hash(seq: np.ndarray, resolution: float) -> str:
    import xxhash

    q = np.round(seq / resolution).astype(np.int64)
    h = xxhash.xxh3_128()
    h.update(np.asarray(q.shape, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(q).tobytes())
    return h.hexdigest()


REST_TOLERANCE = 0.05      # action change under which leading and trailing frames are rest


def _trim_rest(seq: np.ndarray) -> np.ndarray:
    """Drop the frames at each end that repeat the first (last) action: a re-recording that starts
    a few frames later differs from the original only there, and the signature must not see it."""
    head = np.abs(seq - seq[0]).max(axis=1) <= REST_TOLERANCE
    tail = np.abs(seq - seq[-1]).max(axis=1) <= REST_TOLERANCE
    if head.all() or tail.all():
        return seq
    a = max(0, int(np.argmin(head)) - 1)
    b = len(seq) - max(0, int(np.argmin(tail[::-1])) - 1)
    return seq[a:b] if b - a >= 2 else seq


def signature(seq: np.ndarray, points: int = SIGNATURE_POINTS) -> np.ndarray:
    """The sequence resampled to ``points`` steps over normalised time, flattened, scaled so the
    Euclidean distance of two signatures is the RMS per-step distance of the resampled sequences."""
    seq = _trim_rest(seq)
    n = len(seq)
    src = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    grid = np.linspace(0.0, 1.0, points)
    out = np.stack([np.interp(grid, src, seq[:, d]) for d in range(seq.shape[1])], axis=1)
    return (out / math.sqrt(points)).ravel()


def fingerprint(ctx: FingerprintContext, ref: EpisodeRef) -> dict[str, Any]:
    """One episode's exact hash, signature and (float32) action sequence; "error" if unusable."""
    from democli.formats import READERS

    with READERS[ref.format].open(Path(ctx.root), ref) as episode:
        seq = action_sequence(episode)
    if seq is None or len(seq) == 0:
        return {"id": ref.id, "error": "no action keys of one length"}
    if not np.isfinite(seq).all():
        return {"id": ref.id, "error": "non-finite actions"}
    return {"id": ref.id, "hash": exact_hash(seq, ctx.resolution), "frames": int(len(seq)),
            "dims": int(seq.shape[1]), "signature": signature(seq).tolist(),
            "sequence": seq.astype(np.float32) if ctx.keep_sequences else None}


# --- DTW ----------------------------------------------------------------------------------

def _band(n: int, m: int) -> int:
    return max(2, int(math.ceil(BAND * max(n, m))))


def _dtw_numpy(a: np.ndarray, b: np.ndarray, w: int) -> float:
    """Banded DTW, one vectorised row at a time: the in-row recurrence
    D[j] = min(A[j], c[j] + D[j-1]) is a running minimum of A - cumsum(c), plus cumsum(c)."""
    n, m = len(a), len(b)
    prev = np.full(m + 1, np.inf)
    prev[0] = 0.0
    for i in range(1, n + 1):
        centre = i * m / n
        lo, hi = max(1, int(math.floor(centre - w))), min(m, int(math.ceil(centre + w)))
        cur = np.full(m + 1, np.inf)
        if lo <= hi:
            c = np.sqrt(((b[lo - 1:hi] - a[i - 1]) ** 2).sum(axis=1))
            best = np.minimum(prev[lo - 1:hi], prev[lo:hi + 1])
            A = c + best
            C = np.cumsum(c)
            # left neighbour of the band's first cell is outside the band: infinite
            cur[lo:hi + 1] = np.minimum.accumulate(A - C) + C
        prev = cur
    return float(prev[m]) / (n + m)


_NUMBA = None


def _numba_kernel():
    global _NUMBA
    if _NUMBA is None:
        try:
            import numba
        except ImportError:
            _NUMBA = False
            return _NUMBA

        @numba.njit(cache=False, nogil=True)
        def kernel(a, b, w):  # pragma: no cover - compiled
            n, m = a.shape[0], b.shape[0]
            d = a.shape[1]
            prev = np.full(m + 1, np.inf)
            prev[0] = 0.0
            cur = np.empty(m + 1)
            for i in range(1, n + 1):
                centre = i * m / n
                lo = max(1, int(math.floor(centre - w)))
                hi = min(m, int(math.ceil(centre + w)))
                for j in range(m + 1):
                    cur[j] = np.inf
                for j in range(lo, hi + 1):
                    s = 0.0
                    for k in range(d):
                        diff = a[i - 1, k] - b[j - 1, k]
                        s += diff * diff
                    best = prev[j - 1]
                    if prev[j] < best:
                        best = prev[j]
                    if cur[j - 1] < best:
                        best = cur[j - 1]
                    cur[j] = math.sqrt(s) + best
                for j in range(m + 1):
                    prev[j] = cur[j]
            return prev[m] / (n + m)

        _NUMBA = kernel
    return _NUMBA


def dtw_distance(a: np.ndarray, b: np.ndarray, *, use_numba: bool = True) -> float:
    """Banded DTW distance of two (T, D) sequences: accumulated Euclidean cost / (n + m)."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    if a.shape[1] != b.shape[1]:
        return math.inf
    w = _band(len(a), len(b))
    kernel = _numba_kernel() if use_numba else False
    if kernel:
        return float(kernel(a, b, w))
    return _dtw_numpy(a, b, w)


# --- candidates ---------------------------------------------------------------------------

def lsh_candidates(signatures: np.ndarray, radius: float, seed: int = 0) -> np.ndarray:
    """Pairs (i < j) whose signatures share a bucket in at least one LSH table, as a (P, 2) array.

    E2LSH: each table hashes a signature by PROJECTIONS Gaussian projections quantised to
    buckets of width WIDTH_FACTOR x radius. Two signatures within ``radius`` collide in one
    table with probability about (1 - 0.4 / WIDTH_FACTOR)^PROJECTIONS, so missing in all
    TABLES is rare; far-apart pairs almost never collide, which keeps the count near-linear.
    """
    n, dim = signatures.shape
    if n < 2:
        return np.zeros((0, 2), dtype=np.int64)
    rng = np.random.default_rng(seed)
    width = WIDTH_FACTOR * max(radius, 1e-12)
    found = []
    for _ in range(TABLES):
        proj = rng.normal(size=(dim, PROJECTIONS))
        offset = rng.uniform(0.0, width, PROJECTIONS)
        values = signatures @ proj
        keys = np.floor((values + offset) / width).astype(np.int64)
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        inverse = inverse.ravel()
        order = np.argsort(inverse, kind="stable")
        starts = np.concatenate(([0], np.cumsum(counts)))
        for g in np.flatnonzero(counts > 1):
            members = order[starts[g]:starts[g + 1]]
            if len(members) <= BUCKET_CAP:
                ii, jj = np.triu_indices(len(members), 1)
                found.append(np.stack([members[ii], members[jj]], axis=1))
            else:
                members = members[np.argsort(values[members, 0], kind="stable")]
                for k in range(1, BUCKET_WINDOW + 1):
                    found.append(np.stack([members[:-k], members[k:]], axis=1))
    if not found:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = np.concatenate(found)
    pairs = np.sort(pairs, axis=1)
    return np.unique(pairs, axis=0)


def keep_order(ids: list[str], protected: list[bool], scores: list[float] | None) -> list[int]:
    """Indices in the order episodes claim to be kept: protected (--against) first, then by
    score descending (best) or episode id (first); ties by id, so the choice is deterministic."""
    def key(i: int):
        return (not protected[i], -(scores[i] if scores is not None else 0.0), ids[i])
    return sorted(range(len(ids)), key=key)


def resolve_duplicates(order: list[int], edges: dict[int, list[tuple[int, float]]],
                       protected: list[bool]) -> dict[int, tuple[int, float]]:
    """removed index -> (kept twin, distance). Walking the keep order, an episode with an
    already-kept neighbour is a duplicate of the nearest such one; protected ones are never removed."""
    kept: set[int] = set()
    removed: dict[int, tuple[int, float]] = {}
    for i in order:
        twins = [(d, j) for j, d in edges.get(i, []) if j in kept]
        if twins and not protected[i]:
            d, j = min(twins, key=lambda t: (t[0], t[1]))
            removed[i] = (j, d)
        else:
            kept.add(i)
    return removed
