"""dedup: action fingerprints, candidate pairs from a signature grid, banded DTW, and who is kept.

Per episode (in a worker): the action sequence (every action key, concatenated in path
order, as float64), its exact hash at a resolution, and a fixed-length signature; the
sequence itself stays in the worker. In the driver: candidate pairs from a grid over the
signatures' principal directions (never all pairs), DTW only on the candidates, each pair's
actions read again from its files when it is compared (``pair_distances``), then a
deterministic keep order. The driver holds one fixed-size signature per episode, never a
sequence. ``DedupStage`` is the stage: it maps ``fingerprint`` over IN (and --against) and
reduces the prints to pairs.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from democli.checks import emit
from democli.errors import UsageError
from democli.formats import Input, open_input
from democli.formats.episode import EpisodeRef
from democli.stages.base import Outcome, Removal, Setup, Stage, StageResult, outside_link_findings
from democli.version import read_sidecar

SIGNATURE_POINTS = 16  # resampled length of a signature, per action dimension
BAND = 0.1  # Sakoe-Chiba half-width as a share of the longer sequence
# Default near-duplicate threshold on the DTW distance (mean per-step Euclidean distance of
# aligned action vectors, normalised by n + m); docs/dedup.md tells how it was chosen.
NEAR_THRESHOLD = 0.01
# Candidates: signatures within SIGNATURE_RADIUS_FACTOR x the threshold (docs/dedup.md: near
# duplicates measured at most 1.4 x the default threshold, distinct episodes at least 4 x).
SIGNATURE_RADIUS_FACTOR = 3.0
GRID_AXES = 6  # principal directions of the candidate grid (3^6 / 2 neighbour cells)
PCA_SAMPLE = 4096  # signatures the principal directions are computed from (evenly spaced)
CHECK_BYTES = 8 << 20  # signature differences of proposed pairs checked at once


@dataclass(frozen=True)
class FingerprintContext:
    root: str
    resolution: float


def action_sequence(episode) -> np.ndarray | None:
    """(T, D) float64 of every action key in path order, or None when there are none. T or D
    may be 0 (an empty episode, a key of no dimensions): ``unusable`` says so."""
    if "actions" in episode.arrays:
        arrays = [np.asarray(episode.read("actions"))]
    else:
        arrays = [np.asarray(episode.read(p)) for p in episode.paths("actions")]
    # Frame width from the shape, not reshape(T, -1): -1 is ambiguous for an array of 0 frames.
    arrays = [
        a.reshape(len(a), int(np.prod(a.shape[1:], dtype=np.int64))).astype(np.float64)
        for a in arrays
        if a.dtype.kind in "fiub" and a.ndim >= 1
    ]
    if not arrays or len({len(a) for a in arrays}) != 1:
        return None
    return np.concatenate(arrays, axis=1)


def unusable(seq: np.ndarray | None) -> str | None:
    """Why an action sequence cannot be compared for duplicates, or None when it can."""
    if seq is None:
        return "no action keys of one length"
    if len(seq) == 0:
        return "0 frames of actions"
    if seq.shape[1] == 0:
        return "the action keys have 0 dimensions"
    if not np.isfinite(seq).all():
        return "non-finite actions"
    return None


def exact_hash(seq: np.ndarray, resolution: float) -> str:
    import xxhash

    q = np.round(seq / resolution).astype(np.int64)
    h = xxhash.xxh3_128()
    h.update(np.asarray(q.shape, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(q).tobytes())
    return h.hexdigest()


REST_TOLERANCE = 0.05  # action change under which leading and trailing frames are rest


def _crossing(deviation: np.ndarray, tol: float) -> float:
    """Fractional frame index where ``deviation`` (0 at frame 0) first exceeds ``tol``.

    Interpolated between frames: a whole-frame cut moves by one frame between two noisy
    copies of the same ramp, a sub-frame crossing moves by a small fraction of one."""
    above = np.flatnonzero(deviation > tol)
    if len(above) == 0 or above[0] == 0:
        return 0.0
    k = int(above[0])
    lo, hi = deviation[k - 1], deviation[k]
    return k - 1 + float((tol - lo) / (hi - lo)) if hi > lo else float(k)


def active_span(seq: np.ndarray) -> tuple[float, float]:
    """(start, end) in fractional frames of the motion between resting head and tail: a
    re-recording that starts a few frames earlier or later differs from the original only outside."""
    n = len(seq)
    a = _crossing(np.abs(seq - seq[0]).max(axis=1), REST_TOLERANCE)
    b = n - 1 - _crossing(np.abs(seq - seq[-1]).max(axis=1)[::-1], REST_TOLERANCE)
    return (a, b) if b - a >= 1.0 else (0.0, float(n - 1))


def signature(seq: np.ndarray, points: int = SIGNATURE_POINTS) -> np.ndarray:
    """The active span cut into ``points`` equal bins, each the mean of the (piecewise-linear)
    sequence over its bin, flattened and scaled so that the Euclidean distance of two signatures
    is the RMS per-bin distance.

    Bin means, not point samples: a step (a gripper closing) sampled at a point flips between
    its two levels under a sub-frame shift, while its bin mean moves by the shifted fraction;
    averaging also divides the sensor noise by the square root of the frames per bin."""
    seq = np.asarray(seq, dtype=np.float64)
    n = len(seq)
    if n < 2:
        return np.repeat(seq[:1], points, axis=0).ravel() / math.sqrt(points)
    a, b = active_span(seq)
    cum = np.concatenate([np.zeros((1, seq.shape[1])), np.cumsum((seq[1:] + seq[:-1]) / 2, axis=0)])
    edges = np.linspace(a, b, points + 1)
    i = np.clip(np.floor(edges).astype(np.int64), 0, n - 2)
    f = (edges - i)[:, None]
    integral = cum[i] + seq[i] * f + (seq[i + 1] - seq[i]) * f * f / 2
    means = np.diff(integral, axis=0) / ((b - a) / points)
    return (means / math.sqrt(points)).ravel()


def read_sequence(root: str | Path, ref: EpisodeRef) -> np.ndarray | None:
    """The episode's action sequence (``action_sequence``), opened for its actions alone."""
    from democli.formats import open_groups

    with open_groups(Path(root), ref, ("actions",)) as episode:  # the actions are all it reads
        return action_sequence(episode)


def fingerprint(ctx: FingerprintContext, ref: EpisodeRef) -> dict[str, Any]:
    """One episode's exact hash and signature (a float64 array of SIGNATURE_POINTS x dims); "skip"
    (the reason) when its actions cannot be compared (none, 0 frames, 0 dimensions, non-finite
    values). Small and of fixed size: the sequence is read again by ``pair_distances`` if needed."""
    seq = read_sequence(ctx.root, ref)
    reason = unusable(seq)
    if reason is not None:  # not a read failure: the episode is left out of the comparison, and says why
        return {"id": ref.id, "skip": reason}
    assert seq is not None
    return {
        "id": ref.id,
        "hash": exact_hash(seq, ctx.resolution),
        "frames": int(len(seq)),
        "dims": int(seq.shape[1]),
        "signature": signature(seq),
    }


def dtw_sequence(root: str | Path, ref: EpisodeRef) -> np.ndarray:
    """The sequence DTW compares: the action sequence stored as float32 (what the distances in
    docs/dedup.md were measured on). An episode that no longer reads as it was fingerprinted fails."""
    seq = read_sequence(root, ref)
    reason = unusable(seq)
    if reason is not None:
        raise ValueError(f"its actions changed since they were fingerprinted: {reason}")
    assert seq is not None
    return seq.astype(np.float32)


@dataclass(frozen=True)
class PairContext:
    roots: tuple[str, ...]  # by origin: IN's root, then --against's


PAIRS_PER_ITEM = 32  # candidate twins of one episode per pair_distances item


def pair_distances(
    ctx: PairContext, item: tuple[int, EpisodeRef, tuple[tuple[int, EpisodeRef], ...]]
) -> dict[str, Any]:
    """DTW distance (``dtw_distance``) from one episode to each of its candidate twins, in a
    worker that reads their actions itself. ``item``: (origin, ref, ((origin, ref), ...)), an
    origin indexing ``ctx.roots``; the result's "distances" are in the twins' order."""
    origin, ref, twins = item
    a = dtw_sequence(ctx.roots[origin], ref)
    return {"id": ref.id, "distances": [dtw_distance(a, dtw_sequence(ctx.roots[o], r)) for o, r in twins]}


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
            c = np.sqrt(((b[lo - 1 : hi] - a[i - 1]) ** 2).sum(axis=1))
            best = np.minimum(prev[lo - 1 : hi], prev[lo : hi + 1])
            A = c + best
            C = np.cumsum(c)
            # left neighbour of the band's first cell is outside the band: infinite
            cur[lo : hi + 1] = np.minimum.accumulate(A - C) + C
        prev = cur
    return float(prev[m]) / (n + m)


def _dtw_banded(a, b, w):  # pragma: no cover - compiled by numba when it is installed
    """The banded DTW loop of ``_dtw_numpy`` written element by element for numba."""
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


_NUMBA = None


def _numba_kernel():
    """The compiled ``_dtw_banded``, or False without numba. Compiled with ``cache=True``: the
    machine code is written beside this module (or under NUMBA_CACHE_DIR) the first time, and
    every later process, each worker included, loads it instead of compiling again (~0.9 s)."""
    global _NUMBA
    if _NUMBA is None:
        try:
            import numba
        except ImportError:
            _NUMBA = False
            return _NUMBA
        _NUMBA = numba.njit(cache=True, nogil=True)(_dtw_banded)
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


def candidate_pairs(
    signatures: np.ndarray, radius: float, axes: int = GRID_AXES, sample: int = PCA_SAMPLE
) -> tuple[np.ndarray, int]:
    """Every pair (i < j) whose signatures are within ``radius``, as a (P, 2) array, and the
    number of pairs the grid proposed before the exact distance check.

    The signatures are projected on their top ``axes`` principal directions and put in a grid
    of cells of side ``radius``. A projection on a unit vector never lengthens a difference,
    so two signatures within ``radius`` differ by at most ``radius`` on every axis and sit in
    the same or adjacent cells: looking in the 3^axes neighbouring cells misses none of them
    (no probability involved, unlike LSH). Principal, not random, directions: the signatures
    spread mostly along a few, and random ones would shrink every difference by about
    sqrt(dim), putting almost everything in neighbouring cells. Proposed pairs are then kept
    only if their full signature distance is within ``radius``.
    """
    n, dim = signatures.shape
    empty = np.zeros((0, 2), dtype=np.int64)
    if n < 2:
        return empty, 0
    x = signatures - signatures.mean(axis=0)
    rows = x if n <= sample else x[np.linspace(0, n - 1, sample).astype(np.int64)]
    _, _, vt = np.linalg.svd(rows, full_matrices=False)
    m = min(axes, vt.shape[0])
    cells = np.floor(x @ vt[:m].T / max(radius, 1e-12)).astype(np.int64)
    cells -= cells.min(axis=0) - 1
    span = cells.max(axis=0) + 2
    mult = np.cumprod(np.concatenate([[1], span[:-1]]))
    keys = cells @ mult
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    found = []
    proposed = 0
    # Proposed pairs are checked as each offset proposes them, a bounded chunk at a time: the
    # proposals grow faster than the episodes, and their signature differences (dim floats a pair)
    # held all at once were most of the driver's memory.
    chunk = max(1, CHECK_BYTES // (8 * dim))
    for offset in itertools.product((-1, 0, 1), repeat=m):
        offset = np.asarray(offset)
        nonzero = np.flatnonzero(offset)
        if len(nonzero) and offset[nonzero[0]] < 0:
            continue  # the mirrored offset finds the same pairs
        # Needles in sorted order (the sorted keys, shifted) make searchsorted cache-friendly.
        wanted = sorted_keys + int(offset @ mult)
        lo = np.searchsorted(sorted_keys, wanted, "left")
        hi = np.searchsorted(sorted_keys, wanted, "right")
        count = hi - lo
        total = int(count.sum())
        if total == 0:
            continue
        src = np.repeat(order, count)
        first = np.repeat(lo - (np.cumsum(count) - count), count)
        dst = order[first + np.arange(total)]
        if not len(nonzero):
            keep = dst > src
            src, dst = src[keep], dst[keep]
        a, b = np.minimum(src, dst), np.maximum(src, dst)
        proposed += len(a)
        close = np.empty(len(a), dtype=bool)
        for s in range(0, len(a), chunk):
            pa, pb = a[s : s + chunk], b[s : s + chunk]
            close[s : s + len(pa)] = ((signatures[pa] - signatures[pb]) ** 2).sum(axis=1) <= radius * radius
        if close.any():
            found.append(np.stack([a[close], b[close]], axis=1))
    if not found:
        return empty, proposed
    pairs = np.concatenate(found)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))], proposed


def keep_order(ids: list[str], protected: list[bool], scores: list[float] | None) -> list[int]:
    """Indices in the order episodes claim to be kept: protected (--against) first, then by
    score descending (best) or episode id (first); ties by id, so the choice is deterministic."""

    def key(i: int):
        return (not protected[i], -(scores[i] if scores is not None else 0.0), ids[i])

    return sorted(range(len(ids)), key=key)


def resolve_duplicates(
    order: list[int], edges: dict[int, list[tuple[int, float]]], protected: list[bool]
) -> dict[int, tuple[int, float]]:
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


# -- the stage ---------------------------------------------------------------------------------

KEEP = ("first", "best")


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


def split_of(inp: Input) -> dict[str, str]:
    """Each episode's split: the version's splits.json, else a reader's split locator."""
    if inp.manifest is not None and "splits.json" in inp.manifest.get("sidecars", {}):
        data = json.loads(read_sidecar(inp.root, "splits.json"))
        return dict(data.get("episodes", data.get("splits", {})))  # splits.json: {"episodes": {id: split}}
    out = {}
    for ref in inp.refs:  # a reader's split locator: "train:3:12" (split, shard, record)
        if ref.locator and ref.locator.count(":") == 2:
            out[ref.id] = ref.locator.split(":", 1)[0]
    return out


class _Rows:
    """Float64 rows of one width, appended one at a time into a buffer reserved for ``capacity``
    rows: the reserve is address space only until rows are written, so memory grows with them."""

    def __init__(self, capacity: int, width: int) -> None:
        self._buffer = np.empty((max(1, capacity), width))
        self._n = 0

    def append(self, row: np.ndarray) -> None:
        if self._n == len(self._buffer):
            grown = np.empty((2 * len(self._buffer), self._buffer.shape[1]))
            grown[: self._n] = self._buffer
            self._buffer = grown
        self._buffer[self._n] = row
        self._n += 1

    def rows(self) -> np.ndarray:
        return self._buffer[: self._n]


class _Prints:
    """The fingerprints of IN (origin 0) and --against (origin 1) in compact columns, in the
    order they were added: for each comparable episode its id, ref, origin and hash; its
    signature in the rows of its dimension (``members[dims]`` the episodes of those rows)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.ids: list[str] = []
        self.refs: list[EpisodeRef] = []
        self.origins: list[int] = []
        self.hashes: list[str] = []
        self.members: dict[int, list[int]] = {}
        self.signatures: dict[int, _Rows] = {}
        self.skipped: list[str] = []  # IN's episodes not compared: failed or nothing to compare
        self.skip_reasons: dict[str, str] = {}  # IN's episodes with nothing to compare: why
        self.against_failed: list[dict[str, Any]] = []  # --against's failures

    def add(self, origin: int, refs: Iterable[EpisodeRef], results: Iterable[dict[str, Any]]) -> None:
        # results first: zip then drains them, so a wrapper that acts at their end (the F106 list) runs
        for p, ref in zip(results, refs):
            if "error" in p or "skip" in p:
                if origin == 0:
                    self.skipped.append(p["id"])
                    if "skip" in p:
                        self.skip_reasons[p["id"]] = p["skip"]
                elif "error" in p:
                    self.against_failed.append(p)
                continue
            dims, sig = p["dims"], p["signature"]
            rows = self.signatures.get(dims)
            if rows is None:
                rows = self.signatures[dims] = _Rows(self.capacity, len(sig))
            rows.append(sig)
            self.members.setdefault(dims, []).append(len(self.ids))
            self.ids.append(p["id"])
            self.refs.append(ref)
            self.origins.append(origin)
            self.hashes.append(p["hash"])


@dataclass
class DedupResult(StageResult):
    report: dict[str, Any]
    removed: list[dict[str, Any]]
    out: Path | None
    candidates: int = 0
    cleaned: list[Path] = field(default_factory=list)


class DedupStage(Stage[DedupResult]):
    """Exact and near duplicates in IN (and against ``against``); with -o, a version without them."""

    name = "dedup"
    removes = True
    contract_optional = True
    unread = "not compared for duplicates"
    map = fingerprint

    def __init__(
        self,
        against: Path | None = None,
        exact_resolution: float = 0.01,
        near_threshold: float = NEAR_THRESHOLD,
        keep: str = "first",
    ) -> None:
        if keep not in KEEP:
            raise UsageError(f"--keep must be one of {', '.join(KEEP)}; got {keep!r}")
        if not exact_resolution > 0 or not near_threshold >= 0:
            raise UsageError("--exact-resolution must be above 0 and --near-threshold 0 or more")
        self.against, self.exact_resolution, self.near_threshold, self.keep = (
            against,
            exact_resolution,
            near_threshold,
            keep,
        )

    def failure_message(self, result: dict[str, Any]) -> str:
        return f"reading the episode failed: {result['error']} ({result['kind']}); {self.unread}"

    def prepare(self, setup: Setup) -> None:
        self.other = (
            open_input(Path(self.against), "auto", follow_symlinks=setup.run.follow_symlinks)
            if self.against is not None
            else None
        )

    def context(self, setup: Setup) -> FingerprintContext:
        return FingerprintContext(str(setup.inp.root), self.exact_resolution)

    def reduce(self, setup: Setup, results: Iterable[dict[str, Any]]) -> Outcome:
        inp, other, near_threshold = setup.inp, self.other, self.near_threshold
        prints = _Prints(len(inp.refs) + (len(other.refs) if other is not None else 0))
        prints.add(0, inp.refs, results)
        roots = [str(inp.root)]
        if other is not None:
            octx = FingerprintContext(str(other.root), self.exact_resolution)
            prints.add(1, other.refs, setup.map(fingerprint, octx, list(other.refs)))
            roots.append(str(other.root))
        skipped = sorted(prints.skipped)
        # Episodes read but with nothing to compare (0 frames, 0 action dimensions): why, per id.
        skip_reasons = dict(sorted(prints.skip_reasons.items()))
        ids = prints.ids
        protected = [origin == 1 for origin in prints.origins]

        # Edges: exact (same hash) and near (DTW only on the candidate pairs of the signature grid).
        edges: dict[int, list[tuple[int, float]]] = {}
        kinds: dict[tuple[int, int], str] = {}

        def add(i: int, j: int, d: float, kind: str) -> None:
            edges.setdefault(i, []).append((j, d))
            edges.setdefault(j, []).append((i, d))
            kinds[(min(i, j), max(i, j))] = kind

        by_hash: dict[str, list[int]] = {}
        for i, h in enumerate(prints.hashes):
            by_hash.setdefault(h, []).append(i)
        for group in by_hash.values():
            for a in group[1:]:
                add(group[0], a, 0.0, "exact")
        del by_hash
        candidates = 0
        compare: list[tuple[int, int]] = []  # candidate pairs not exact duplicates, in the order found
        if len(ids) > 1:
            radius = max(near_threshold, 1e-6) * SIGNATURE_RADIUS_FACTOR
            for dim in sorted(prints.signatures):
                members, sigs = prints.members[dim], prints.signatures.pop(dim).rows()
                near, _proposed = candidate_pairs(sigs, radius)
                del sigs
                candidates += len(near)
                for a, b in near.tolist():
                    i, j = members[a], members[b]
                    # Two --against episodes are both kept whatever their distance: not compared.
                    if (min(i, j), max(i, j)) not in kinds and not (protected[i] and protected[j]):
                        compare.append((i, j))
        prints.signatures.clear()
        failed_pairs: list[dict[str, Any]] = []
        for (i, j), d in zip(compare, self._distances(prints, roots, compare, failed_pairs)):
            if d < near_threshold:
                add(i, j, d, "near")
        scores = self._scores(setup, ids, protected) if self.keep == "best" else None
        order = keep_order(ids, protected, scores)
        removed_idx = resolve_duplicates(order, edges, protected)

        splits = split_of(inp)
        findings: list[tuple[str, dict[str, Any]]] = []
        pairs: list[dict[str, Any]] = []
        for (i, j), kind in sorted(kinds.items(), key=lambda kv: (ids[kv[0][0]], ids[kv[0][1]])):
            if protected[i] and protected[j]:
                continue
            # The finding sits on the episode that would go: the unprotected one, else the later id.
            a, b = (i, j) if (protected[j] or (not protected[i] and ids[i] > ids[j])) else (j, i)
            d = next(dd for jj, dd in edges[a] if jj == b)
            what = (
                "exact duplicate" if kind == "exact" else f"near duplicate (DTW distance {d:.4g} < {near_threshold:g})"
            )
            if protected[b]:
                code, suffix = "Q304", " of the --against dataset"
            elif splits.get(ids[a]) and splits.get(ids[b]) and splits[ids[a]] != splits[ids[b]]:
                code, suffix = (
                    "Q303",
                    f" ({ids[a]} is in {splits[ids[a]]}, {ids[b]} in {splits[ids[b]]}): split leakage",
                )
            else:
                code, suffix = ("Q301" if kind == "exact" else "Q302"), ""
            findings.append((ids[b], emit(code, f"{what} of {ids[b]}{suffix}", episode=ids[a])))
            pairs.append({"episode": ids[a], "twin": ids[b], "code": code, "distance": round(d, 6)})
        findings += [("", f) for f in setup.unread + failed_pairs + self._against_unread(prints.against_failed)]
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
                )
            )
        return Outcome(
            len(inp.refs) + len(inp.outside_links),
            [f for _, f in findings],
            sections={
                "skipped": skipped,
                "near_threshold": near_threshold,
                "exact_resolution": self.exact_resolution,
                "keep": self.keep,
            },
            removals=removed,
            options={
                "exact_resolution": self.exact_resolution,
                "near_threshold": near_threshold,
                "keep": self.keep,
                "against": self._name() if other is not None else None,
            },
            extra={"pairs": pairs, "skipped": skip_reasons, "candidates": candidates},
        )

    def report(self, setup: Setup, outcome: Outcome, make: Callable[..., dict[str, Any]]) -> dict[str, Any]:
        report = make(outcome.findings, outcome.checked, **outcome.sections)
        on = {(f["episode"], f["code"]) for f in report["findings"]}  # the pairs of the findings kept
        pairs = [p for p in outcome.extra["pairs"] if (p["episode"], p["code"]) in on]
        report["dedup"] = {"pairs": pairs, "skipped": outcome.extra["skipped"]}
        return report

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> DedupResult:
        removed = [r.to_dict() for r in outcome.removals]
        return DedupResult(report, removed, None, outcome.extra["candidates"])

    def _distances(
        self, prints: _Prints, roots: list[str], pairs: list[tuple[int, int]], failed: list[dict[str, Any]]
    ) -> list[float]:
        """The DTW distance of each pair (i < j), computed by ``pair_distances`` in this process,
        each item one episode and up to PAIRS_PER_ITEM of its twins. A failed item's
        pairs are not compared (infinite distance) and its episode gets an F106 in ``failed``."""
        ids, refs, origins = prints.ids, prints.refs, prints.origins
        twins: dict[int, list[int]] = {}
        for i, j in pairs:
            twins.setdefault(i, []).append(j)
        items, spans = [], []
        for i, js in twins.items():
            for s in range(0, len(js), PAIRS_PER_ITEM):
                chunk = js[s : s + PAIRS_PER_ITEM]
                items.append((origins[i], refs[i], tuple((origins[j], refs[j]) for j in chunk)))
                spans.append((i, chunk))
        if not items:
            return []

        # In this process, once the fingerprint workers are gone, not in workers: each would import
        # numba for the kernel (~110 MB more a worker), and at 5,000 episodes (-j 2) the run took
        # 447 MB (process tree RSS) and 20.6 CPU s with them, 205 MB and 15.5 s without.
        from democli.executors.base import Failure, SerialExecutor

        found: dict[tuple[int, int], float] = {}
        for k, r in SerialExecutor().map(pair_distances, items, PairContext(tuple(roots))):
            i, chunk = spans[k]
            if isinstance(r, Failure):
                failed.append(
                    emit(
                        "F106",
                        f"reading the actions of it or of its {len(chunk)} candidate twin(s) again for DTW failed: "
                        f"{r.message} ({r.kind}); not compared for near duplicates",
                        episode=ids[i],
                    )
                )
                continue
            for j, d in zip(chunk, r["distances"]):
                found[(i, j)] = d
        return [found.get(p, math.inf) for p in pairs]

    def _against_unread(self, failed: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """F106 for each --against episode whose fingerprint could not be read and F108 for each
        link left out of that folder: none of them was compared, so a duplicate among them would
        go unseen. Their findings have no episode (its id is not one of IN's) and name the folder."""
        out = [
            emit(
                "F106",
                f"--against {self._name()}: reading episode {p['id']} failed: "
                f"{p['error']} ({p['kind']}); not compared for duplicates",
            )
            for p in failed
        ]
        if self.other is not None:
            out += outside_link_findings(self.other, f"the --against folder {self._name()}", episodes=False)
        return out

    def _name(self) -> str:
        """How the --against dataset is named in what dedup writes: never a machine path."""
        if self.other is not None and self.other.manifest:
            return str(self.other.manifest["name"])
        return Path(self.against).name if self.against is not None else "(--against)"

    def _scores(self, setup: Setup, ids: list[str], protected: list[bool]) -> list[float]:
        """Composite quality score (democli.stages.metrics, as filter computes it) of each usable
        episode; IN's episodes are scored against the others of their variant in IN. ``--against``
        episodes are kept whatever their score, so they get 0."""
        from democli.stages.metrics import score_episodes

        if setup.resolved is None:
            raise UsageError(
                "--keep best needs a contract to compute quality metrics",
                hint="pass --contract PATH, or use --keep first",
            )
        records = setup.map(
            measure_quality,
            QualityContext(str(setup.inp.root), setup.contract),
            list(setup.inp.refs),
            lambda ref, f: {"id": ref.id, "variant": None, "success": None, "metrics": {}},
        )
        scored = score_episodes(list(records))
        return [0.0 if prot else float(scored.get(i, {}).get("score", 0.0)) for i, prot in zip(ids, protected)]
