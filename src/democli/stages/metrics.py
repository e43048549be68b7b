"""Per-episode quality metrics and the composite score, shared by ``filter`` and ``dedup --keep best``.

Public interface (kept stable; other stages import it):

``episode_metrics(view) -> dict``
    The raw metrics of one episode, a small JSON-able dict, computed in a worker from an
    ``EpisodeView``: ``mean_jerk`` (m/s³, mean over frames and arms, after the documented
    smoothing of ``checks.smoothing``), ``smoothness`` (``1 / (1 + mean_jerk)``),
    ``path_efficiency`` (straight-line distance / path length of the smoothed positions,
    measured between consecutive stops and summed, mean over arms: a pick-and-place is a
    chain of intended moves, and its start-to-end line says nothing about detours),
    ``path_length`` (m), ``duration_s``, ``pauses`` and ``pause_s`` (idle
    stretches of at least ``MIN_PAUSE_S``, idle as rule T107 defines it), ``action_magnitude``
    (mean L2 norm per frame of the continuous action keys), ``saturation`` (share of
    continuous-key samples at a range bound), ``frames``. A metric that cannot be computed
    (no positions, non-finite values) is ``None``.

``resolve_success(metadata, annotation=None) -> (bool | None, source)``
    Success by precedence: an adjudicated annotation, the metadata's ``success``, a machine
    proposal in the annotation; ``source`` is ``"annotation"``, ``"metadata"``,
    ``"proposal"`` or ``None``.

``score_episodes(records, weights=None) -> dict[id, dict]``
    ``records``: an iterable of ``{"id", "variant", "success", "metrics"}``. Returns per id
    ``{"score", "components", "duration_percentile", "action_magnitude_z", "outlier"}``.
    The score in [0, 1] compares an episode with the others of its variant only; pass just
    the episodes to be compared (dedup: a duplicate group plus its variant peers, or only
    the group). Deterministic: independent of the order of ``records``.

``DEFAULT_WEIGHTS``, ``parse_weights(text) -> dict``
    The composite's weights and the parser of ``--weights success=0.3,duration=0.1``.

The score (docs/filter.md): for each scored metric, a within-variant percentile of the
episode, oriented so that 1 is best — smoother, more efficient, shorter, fewer pauses. The
percentile is read from a normal fit to the variant's median and MAD (robust to the very
outliers it is meant to find), so an episode far beyond the rest gets a percentile near 0
rather than merely the lowest rank. Success contributes 1 (success), 0.5 (unknown) or 0
(failure). The composite is the weighted geometric mean of the components (each floored at
``FLOOR``): one very bad metric sinks an episode, which a weighted average would hide.
"""

from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np

from democli.checks import smoothing
from democli.checks.base import runs
from democli.checks.timing import idle_mask
from democli.checks.view import EpisodeView
from democli.errors import UsageError

MIN_PAUSE_S = 1.0  # an idle stretch shorter than this is a hold, not a pause
STOP_SHARE = 0.1  # slower than this share of the 95th-percentile speed: a stop between moves
OUTLIER_Z = 3.0  # action magnitude beyond this many sigma of the dataset: outlier
FLOOR = 1e-6  # smallest component, so one zero does not erase the other weights
DEFAULT_WEIGHTS = {"success": 0.2, "smoothness": 0.25, "efficiency": 0.2, "duration": 0.2, "pauses": 0.15}

# metric -> (value transform, +1 when larger is better else -1, smallest spread in transformed units).
# Logs for jerk and duration: their spread is multiplicative. The spread floors keep a variant
# whose episodes all agree (every pause 0 s) from calling a small difference extreme.
_SCORED = {
    "smoothness": ("mean_jerk", math.log, -1, 0.25),
    "efficiency": ("path_efficiency", float, +1, 0.005),
    "duration": ("duration_s", math.log, -1, 0.1),
    "pauses": ("pause_s", float, -1, 0.5),
}

SIGNAL_METRIC = {name: spec[0] for name, spec in _SCORED.items()}  # score component -> the metric it reads


def parse_weights(text: str | None) -> dict[str, float]:
    """``success=0.3,duration=0.1``: listed weights replace the defaults, others keep theirs."""
    weights = dict(DEFAULT_WEIGHTS)
    if not text:
        return weights
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        name, sep, value = part.partition("=")
        name = name.strip()
        if not sep or name not in DEFAULT_WEIGHTS:
            raise UsageError(f"--weights: {part!r} should be NAME=NUMBER with NAME one of {', '.join(DEFAULT_WEIGHTS)}")
        try:
            w = float(value)
        except ValueError:
            raise UsageError(f"--weights: {name}={value!r} is not a number") from None
        if not math.isfinite(w) or w < 0:
            raise UsageError(f"--weights: {name} must be a number of 0 or more, got {value}")
        weights[name] = w
    if sum(weights.values()) <= 0:
        raise UsageError("--weights: at least one weight must be above 0")
    return weights


def resolve_success(metadata: dict | None, annotation: dict | None = None) -> tuple[bool | None, str | None]:
    """Success by precedence: adjudicated annotation, metadata, machine proposal.

    An annotation's ``success`` is either a bool (a person wrote it: adjudicated) or
    ``{"value": bool, "status": "adjudicated" | "proposed"}``.
    """
    proposal = None
    if annotation:
        s = annotation.get("success")
        if isinstance(s, bool):
            return s, "annotation"
        if isinstance(s, dict) and isinstance(s.get("value"), bool):
            if s.get("status", "adjudicated") == "adjudicated":
                return s["value"], "annotation"
            proposal = s["value"]
    if metadata and isinstance(metadata.get("success"), bool):
        return metadata["success"], "metadata"
    if proposal is not None:
        return proposal, "proposal"
    return None, None


def _finite(x: np.ndarray) -> bool:
    return bool(np.isfinite(x).all())


def episode_metrics(view: EpisodeView) -> dict[str, Any]:
    """The raw quality metrics of one episode (see the module docstring)."""
    ts = view.clean_timestamps
    out: dict[str, Any] = {
        "frames": int(view.frames or 0),
        "duration_s": None,
        "mean_jerk": None,
        "smoothness": None,
        "path_efficiency": None,
        "path_length": None,
        "pauses": None,
        "pause_s": None,
    }
    if ts is not None:
        out["duration_s"] = float(ts[-1] - ts[0])
        positions = [(p, x) for p, x in view.positions() if _finite(x)]
        if positions and len(positions) == len(view.contract.positions):
            jerks, effs, lengths = [], [], []
            for _key, pos in positions:
                jerks.append(float(np.mean(smoothing.jerk_magnitude(ts, pos, view.grid))))
                _grid, xs, _dt = smoothing.smoothed(ts, pos, view.grid)
                length, straight = _path(xs)
                lengths.append(length)
                effs.append(straight / length if length > 1e-9 else 1.0)
            out["mean_jerk"] = float(np.mean(jerks))
            out["smoothness"] = 1.0 / (1.0 + out["mean_jerk"])
            out["path_efficiency"] = float(np.mean(effs))
            out["path_length"] = float(np.sum(lengths))
            idle = idle_mask(view)
            pauses = [ts[b] - ts[a] for a, b in runs(idle) if ts[b] - ts[a] >= MIN_PAUSE_S]
            out["pauses"] = len(pauses)
            out["pause_s"] = float(sum(pauses))
    out["action_magnitude"], out["saturation"] = _actions(view)
    return out


def _path(xs: np.ndarray) -> tuple[float, float]:
    """Path length, and the sum of straight lines between consecutive stops (and the ends).

    A stop is the slowest grid point of a stretch below ``STOP_SHARE`` of the episode's
    95th-percentile step length: where one intended move ends and the next begins.
    """
    steps = np.linalg.norm(np.diff(xs, axis=0), axis=1)
    if steps.size == 0:
        return 0.0, 0.0
    slow = steps < STOP_SHARE * float(np.percentile(steps, 95))
    stops = sorted({0, len(xs) - 1, *(a + int(np.argmin(steps[a : b + 1])) for a, b in runs(slow))})
    straight = sum(float(np.linalg.norm(xs[b] - xs[a])) for a, b in zip(stops, stops[1:]))
    return float(steps.sum()), straight


def _actions(view: EpisodeView) -> tuple[float | None, float | None]:
    continuous, at_bound, samples = [], 0, 0
    for path, spec in view.value_keys():
        if spec is None or spec.kind != "continuous":
            continue
        arr = view.values(path)
        if arr is None or len(arr) == 0 or not _finite(arr):
            continue
        if path.startswith("actions/"):
            continuous.append(arr)
        if spec.range is not None:
            lo, hi = spec.bounds(arr.shape[1])  # per dimension when the contract says so
            tol = 1e-6 * (hi - lo)  # as rule V103
            at_bound += int(((np.abs(arr - lo) <= tol) | (np.abs(arr - hi) <= tol)).sum())
            samples += arr.size
    magnitude = None
    if continuous and len({len(a) for a in continuous}) == 1:
        magnitude = float(np.linalg.norm(np.concatenate(continuous, axis=1), axis=1).mean())
    return magnitude, (at_bound / samples if samples else None)


def _robust_percentiles(values: list[float | None], sign: int, floor: float) -> list[float]:
    """Each value's percentile (1 best) under a normal fit to the median and MAD; None -> 0.5."""
    known = np.array([v for v in values if v is not None], dtype=np.float64)
    if known.size == 0:
        return [0.5] * len(values)
    centre = float(np.median(known))
    spread = max(1.4826 * float(np.median(np.abs(known - centre))), floor)
    out = []
    for v in values:
        if v is None:
            out.append(0.5)
        else:
            z = sign * (v - centre) / spread
            out.append(0.5 * math.erfc(-z / math.sqrt(2.0)))
    return out


def _midranks(values: list[float | None]) -> list[float | None]:
    """Empirical percentile in [0, 1] (ties share their mean rank); None stays None."""
    known = sorted(v for v in values if v is not None)
    n = len(known)
    out: list[float | None] = []
    for v in values:
        if v is None:
            out.append(None)
            continue
        below = np.searchsorted(known, v, side="left")
        upto = np.searchsorted(known, v, side="right")
        out.append(float((below + upto) / 2 / n) if n > 1 else 0.5)
    return out


def _transform(fn, v):
    if v is None:
        return None
    if fn is math.log:
        return math.log(max(v, 1e-12))
    return float(v)


def score_episodes(
    records: Iterable[dict[str, Any]], weights: dict[str, float] | None = None
) -> dict[str, dict[str, Any]]:
    """Composite score and dataset-relative metrics of each record (see the module docstring)."""
    weights = dict(DEFAULT_WEIGHTS if weights is None else weights)
    records = sorted(records, key=lambda r: r["id"])
    out: dict[str, dict[str, Any]] = {r["id"]: {"components": {}} for r in records}

    by_variant: dict[Any, list[dict]] = {}
    for r in records:
        by_variant.setdefault(str(r.get("variant")), []).append(r)
    for group in by_variant.values():
        for name, (metric, fn, sign, floor) in _SCORED.items():
            values = [_transform(fn, r["metrics"].get(metric)) for r in group]
            for r, p in zip(group, _robust_percentiles(values, sign, floor)):
                out[r["id"]]["components"][name] = p
        for r, p in zip(group, _midranks([r["metrics"].get("duration_s") for r in group])):
            out[r["id"]]["duration_percentile"] = p

    mags = np.array(
        [r["metrics"]["action_magnitude"] for r in records if r["metrics"].get("action_magnitude") is not None],
        dtype=np.float64,
    )
    mean, std = (float(mags.mean()), float(mags.std())) if mags.size else (0.0, 0.0)
    total = sum(weights.values())
    for r in records:
        o = out[r["id"]]
        s = r.get("success")
        o["components"]["success"] = 1.0 if s is True else 0.0 if s is False else 0.5
        m = r["metrics"].get("action_magnitude")
        z = (m - mean) / std if m is not None and std > 0 else (0.0 if m is not None else None)
        o["action_magnitude_z"] = z
        o["outlier"] = z is not None and abs(z) > OUTLIER_Z
        log_score = sum(w * math.log(max(o["components"][k], FLOOR)) for k, w in weights.items()) / total
        o["score"] = math.exp(log_score)
    return out
