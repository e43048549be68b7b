"""probe: a behaviour-cloning policy trained as the dataset's last check (docs/probe.md).

Pure numpy: a 2-layer MLP (two hidden layers, ReLU) from the low-dimensional state to the
action, trained with Adam on mean squared error in normalised units, full determinism from
a seed (weights and minibatch order come from ``numpy.random.default_rng([seed, ...])``).
torch, where importable, runs the same network from the same initial weights and batches
(``backend="torch"``).

``ProbeStage`` is the stage ``pipeline.run_stage`` runs: its map (``episode_vectors``) reads
each chosen train and val episode's state and action vectors in a worker, its reduce folds
them in episode-id order into the training set, trains, and turns what it sees into P
findings and T112; with -o the runner writes a version carrying reports/probe.json.

Episodes are (T, S) state and (T, A) action arrays. A probe row pairs the state at frame t
with the action at t + k; every shift k of the scan uses the same frames t (those with
t - MAX_SHIFT >= 0 and t + MAX_SHIFT < T), so their losses compare like with like.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from democli import __version__
from democli.contract import Contract
from democli.errors import InputError, UsageError
from democli.exporters.vectors import Layout, concat, layout_of, metadata_of
from democli.formats import Input, open_episode
from democli.formats.episode import EpisodeRef
from democli.stages.base import Outcome, Setup, Stage, StageResult, version_splits
from democli.version import has_sidecar, read_sidecar

MAX_SHIFT = 5
DTYPE = np.float32
EPS = 1e-8


@dataclass(frozen=True)
class Config:
    epochs: int = 50
    hidden: int = 128
    batch: int = 256
    lr: float = 1e-3
    seed: int = 0
    scan_epochs: int = 10  # the shift scan's 11 trainings each run this many epochs
    scan_frames: int = 20000  # and on at most this many training rows (evenly spaced)
    backend: str = "numpy"


# ---------------------------------------------------------------- normalisation


@dataclass(frozen=True)
class Scaler:
    """x -> (x - shift) / scale per dimension; identity where a key is not normalised."""

    shift: np.ndarray
    scale: np.ndarray

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.shift) / self.scale).astype(DTYPE, copy=False)

    @classmethod
    def identity(cls, dims: int) -> "Scaler":
        return cls(np.zeros(dims, DTYPE), np.ones(dims, DTYPE))


def scaler_of(parts: Sequence[tuple[str, int]], stats: dict[str, Any]) -> Scaler:
    """The normalisation stats.json prescribes for a vector made of ``parts`` ((path, dims) each):
    mean_std, min_max and quantile (q01..q99) to about unit scale; none or absent: identity."""
    shift, scale = [], []
    for path, dims in parts:
        f = stats.get(path)
        policy = (f or {}).get("policy", "none")
        if f is None or policy == "none":
            lo, sc = np.zeros(dims), np.ones(dims)
        elif policy == "min_max":
            lo_, hi_ = np.asarray(f["min"], float), np.asarray(f["max"], float)
            lo, sc = (lo_ + hi_) / 2, (hi_ - lo_) / 2
        elif policy == "quantile":
            lo_, hi_ = np.asarray(f["q01"], float), np.asarray(f["q99"], float)
            lo, sc = (lo_ + hi_) / 2, (hi_ - lo_) / 2
        else:
            lo, sc = np.asarray(f["mean"], float), np.asarray(f["std"], float)
        if lo.size != dims:
            lo, sc = np.zeros(dims), np.ones(dims)
        shift.append(lo)
        scale.append(np.maximum(np.abs(sc), EPS))
    if not shift:
        return Scaler.identity(0)
    return Scaler(np.concatenate(shift).astype(DTYPE), np.concatenate(scale).astype(DTYPE))


# ---------------------------------------------------------------- rows


def rows(
    episodes: Iterable[tuple[np.ndarray, np.ndarray]], shift: int = 0, stride: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(state[t], action[t + shift]) over the frames every shift shares, and the row's episode index."""
    xs, ys, owner = [], [], []
    for i, (state, action) in enumerate(episodes):
        n = len(state)
        t = np.arange(MAX_SHIFT, n - MAX_SHIFT, stride)
        if len(t) == 0:
            continue
        xs.append(state[t])
        ys.append(action[t + shift])
        owner.append(np.full(len(t), i, dtype=np.int64))
    if not xs:
        return np.zeros((0, 0), DTYPE), np.zeros((0, 0), DTYPE), np.zeros(0, np.int64)
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(owner)


def every_nth(n: int, cap: int) -> np.ndarray:
    """At most ``cap`` indices of range(n), evenly spaced, first included."""
    if n <= cap:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, cap).round().astype(np.int64))


# ---------------------------------------------------------------- the network


def init_weights(sizes: Sequence[int], seed: int, run: int) -> list[np.ndarray]:
    """He-uniform weights, zero biases: [W1, b1, W2, b2, W3, b3]."""
    rng = np.random.default_rng([seed, run, 0])
    out = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        bound = math.sqrt(6.0 / fan_in) if fan_out != sizes[-1] else math.sqrt(3.0 / fan_in)
        out.append(rng.uniform(-bound, bound, (fan_in, fan_out)).astype(DTYPE))
        out.append(np.zeros(fan_out, DTYPE))
    return out


def _forward(w: list[np.ndarray], x: np.ndarray):
    h1 = np.maximum(x @ w[0] + w[1], 0)
    h2 = np.maximum(h1 @ w[2] + w[3], 0)
    return h1, h2, h2 @ w[4] + w[5]


def predict(w: list[np.ndarray], x: np.ndarray, batch: int = 8192) -> np.ndarray:
    out = [_forward(w, x[i : i + batch])[2] for i in range(0, len(x), batch)]
    return np.concatenate(out) if out else np.zeros((0, w[5].size), DTYPE)


def mse(pred: np.ndarray, y: np.ndarray) -> float:
    if y.size == 0:
        return float("nan")
    with np.errstate(over="ignore", invalid="ignore"):
        d = pred.astype(np.float64) - y
        return float(np.mean(d * d))


def _grads(w: list[np.ndarray], x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    h1, h2, out = _forward(w, x)
    g = (2.0 / out.size) * (out - y)
    gw3, gb3 = h2.T @ g, g.sum(0)
    g = (g @ w[4].T) * (h2 > 0)
    gw2, gb2 = h1.T @ g, g.sum(0)
    g = (g @ w[2].T) * (h1 > 0)
    return [x.T @ g, g.sum(0), gw2, gb2, gw3, gb3]


def batches(n: int, batch: int, seed: int, run: int, epoch: int) -> list[np.ndarray]:
    order = np.random.default_rng([seed, run, epoch + 1]).permutation(n)
    return [order[i : i + batch] for i in range(0, n, batch)]


def train(
    x: np.ndarray, y: np.ndarray, xv: np.ndarray, yv: np.ndarray, cfg: Config, run: int, epochs: int | None = None
) -> tuple[list[np.ndarray], list[float], list[float]]:
    """Adam on MSE; returns the weights and the train and val loss after every epoch."""
    epochs = cfg.epochs if epochs is None else epochs
    w = init_weights([x.shape[1], cfg.hidden, cfg.hidden, y.shape[1]], cfg.seed, run)
    if cfg.backend == "torch":
        return _train_torch(w, x, y, xv, yv, cfg, run, epochs)
    with one_blas_thread():
        return _train_numpy(w, x, y, xv, yv, cfg, run, epochs)


def _train_numpy(w, x, y, xv, yv, cfg: Config, run: int, epochs: int):
    m = [np.zeros_like(p) for p in w]
    v = [np.zeros_like(p) for p in w]
    b1, b2, step = 0.9, 0.999, 0
    train_curve, val_curve = [], []
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for epoch in range(epochs):
            for idx in batches(len(x), cfg.batch, cfg.seed, run, epoch):
                step += 1
                grads = _grads(w, x[idx], y[idx])
                lr = cfg.lr * math.sqrt(1 - b2**step) / (1 - b1**step)
                for p, g, mp, vp in zip(w, grads, m, v):
                    mp *= b1
                    mp += (1 - b1) * g
                    vp *= b2
                    vp += (1 - b2) * (g * g)
                    p -= (lr * mp / (np.sqrt(vp) + 1e-8)).astype(DTYPE, copy=False)
            train_curve.append(mse(predict(w, x), y))
            val_curve.append(mse(predict(w, xv), yv))
            if not math.isfinite(train_curve[-1]):
                break  # diverged: the rest of the curve is NaN
    return w, train_curve, val_curve


def _train_torch(w0, x, y, xv, yv, cfg: Config, run: int, epochs: int):
    """The same network, initial weights, batches and Adam in torch (CPU, float32)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as one_blas_thread: small products, one summation order
    try:
        return _torch_loop(torch, w0, x, y, xv, yv, cfg, run, epochs)
    finally:
        torch.set_num_threads(threads)


def _torch_loop(torch, w0, x, y, xv, yv, cfg: Config, run: int, epochs: int):
    params = [torch.tensor(p, requires_grad=True) for p in w0]
    opt = torch.optim.Adam(params, lr=cfg.lr, betas=(0.9, 0.999), eps=1e-8)
    tx, ty = torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(np.ascontiguousarray(y))

    def net(inp):
        h = torch.relu(inp @ params[0] + params[1])
        h = torch.relu(h @ params[2] + params[3])
        return h @ params[4] + params[5]

    train_curve, val_curve = [], []
    for epoch in range(epochs):
        for idx in batches(len(x), cfg.batch, cfg.seed, run, epoch):
            i = torch.from_numpy(idx)
            opt.zero_grad()
            loss = torch.mean((net(tx[i]) - ty[i]) ** 2)
            loss.backward()
            opt.step()
        w = [p.detach().numpy().copy() for p in params]
        train_curve.append(mse(predict(w, x), y))
        val_curve.append(mse(predict(w, xv), yv))
        if not math.isfinite(train_curve[-1]):
            break
    return [p.detach().numpy().copy() for p in params], train_curve, val_curve


def torch_available() -> bool:
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


# ---------------------------------------------------------------- verdicts

PLATEAU_WINDOW = 10  # epochs over which the val loss is judged flat
PLATEAU_CHANGE = 0.05  # ... when it moves by less than this share of its level
BASELINE_MARGIN = 0.9  # a policy must beat the mean action's val loss by 10% to count as learning


DIVERGED_OVER_BASELINE = 10.0  # a val loss this many times the mean action's is a blow-up, not a failure to learn


def diverged(train_curve: list[float], val_curve: list[float], baseline: float | None = None) -> bool:
    """A non-finite loss, a training loss that ends above where it started, a val loss that
    ends more than 3x its best, or one that never comes within 10x the mean action's."""
    if not train_curve or not all(math.isfinite(v) for v in train_curve + val_curve):
        return True
    if train_curve[-1] > train_curve[0]:
        return True
    if baseline is not None and min(val_curve) > DIVERGED_OVER_BASELINE * baseline:
        return True
    return val_curve[-1] > 3 * min(val_curve)


def verdict(train_curve: list[float], val_curve: list[float], baseline: float) -> str:
    """diverged | no_better_than_baseline | improving | overfitting | plateau.

    improving: the val loss still fell by over PLATEAU_CHANGE across the last PLATEAU_WINDOW
    epochs; overfitting: it ends over 1.5x its best; plateau otherwise (the guide's "plateaus at
    a reasonable level": flat, or drifting up a little past its best).
    """
    if diverged(train_curve, val_curve, baseline):
        return "diverged"
    best = min(val_curve)
    if best >= BASELINE_MARGIN * baseline:
        return "no_better_than_baseline"
    before = val_curve[-PLATEAU_WINDOW - 1] if len(val_curve) > PLATEAU_WINDOW else val_curve[0]
    if len(val_curve) > 1 and val_curve[-1] < (1 - PLATEAU_CHANGE) * before:
        return "improving"
    if val_curve[-1] > 1.5 * best:
        return "overfitting"
    return "plateau"


def r2(pred: np.ndarray, y: np.ndarray, mean: np.ndarray) -> list[float | None]:
    """Per action dimension, 1 - SSE / SS around the train mean; None where the val target never varies."""
    d = pred.astype(np.float64) - y
    sse = (d * d).sum(0)
    c = y.astype(np.float64) - mean
    sst = (c * c).sum(0)
    return [None if s <= EPS * max(1, len(y)) else float(1 - e / s) for e, s in zip(sse, sst)]


def ridge_loss(x: np.ndarray, y: np.ndarray, xv: np.ndarray, yv: np.ndarray, alpha: float = 1e-3) -> float:
    """Val MSE of a ridge regression (intercept unpenalised, float64 normal equations)."""
    if len(x) == 0 or len(xv) == 0:
        return float("nan")
    x64, y64 = x.astype(np.float64), y.astype(np.float64)
    mx, my = x64.mean(0), y64.mean(0)
    xc = x64 - mx
    gram = xc.T @ xc + alpha * len(x) * np.eye(x.shape[1])
    coef = np.linalg.solve(gram, xc.T @ (y64 - my))
    return mse((xv.astype(np.float64) - mx) @ coef + my, yv)


def random_features(x: np.ndarray, seed: int, features: int = 256) -> np.ndarray:
    """cos(x W / 2 + b): a fixed random basis (Gaussian W, uniform phase) for a closed-form
    nonlinear fit; seeded, so every run draws the same basis."""
    rng = np.random.default_rng([seed, 7, x.shape[1]])
    w = rng.normal(size=(x.shape[1], features))
    b = rng.uniform(-math.pi, math.pi, features)
    return np.cos(x.astype(np.float64) @ w * 0.5 + b)


def ridge_fit(f: np.ndarray, y: np.ndarray, alpha: float = 1e-3):
    """Ridge on features ``f`` (intercept unpenalised): returns predict(features) -> y."""
    f64, y64 = f.astype(np.float64), y.astype(np.float64)
    mf, my = f64.mean(0), y64.mean(0)
    fc = f64 - mf
    coef = np.linalg.solve(fc.T @ fc + alpha * len(f) * np.eye(f.shape[1]), fc.T @ (y64 - my))
    return lambda g: (g.astype(np.float64) - mf) @ coef + my


LAG_TOLERANCE = 0  # frames: a best shift within this of 0 is a convention, not a bug
LAG_GAIN = 0.05  # the best shift must beat shift 0's val loss by this share


def best_shift(losses: dict[int, float], baseline: float, tolerance: int = LAG_TOLERANCE) -> int:
    """The shift whose val loss is lowest, when it beats shift 0 by LAG_GAIN, lies beyond
    ``tolerance`` and beats the mean action (``baseline``) by BASELINE_MARGIN; otherwise 0
    (where no shift explains the action, there is no alignment to judge)."""
    finite = {k: v for k, v in losses.items() if math.isfinite(v)}
    if 0 not in finite:
        return 0
    k = min(finite, key=lambda s: (finite[s], abs(s), s))
    if abs(k) <= tolerance or finite[k] > (1 - LAG_GAIN) * finite[0] or finite[k] >= BASELINE_MARGIN * baseline:
        return 0
    return k


def moments(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = x.astype(np.float64)
    return x.mean(0), x.std(0)


STATS_MEAN_TOL = 0.05  # |mean difference| over this share of the train std (or of 1e-6) is a mismatch
STATS_STD_TOL = 0.05  # |std ratio - 1| over this is a mismatch


def stats_mismatch(recorded: dict[str, Any], path: str, mean: np.ndarray, std: np.ndarray) -> list[dict]:
    """Dimensions whose stats.json mean or std differs from the train split's own."""
    if "mean" not in recorded or "std" not in recorded:
        return []
    rm, rs = np.asarray(recorded["mean"], float).ravel(), np.asarray(recorded["std"], float).ravel()
    if rm.size != mean.size:
        return [{"dim": None, "recorded": [rm.size], "train": [mean.size]}]
    out = []
    for d in range(mean.size):
        scale = max(std[d], 1e-6)
        bad_mean = abs(rm[d] - mean[d]) > STATS_MEAN_TOL * scale
        bad_std = abs(rs[d] - std[d]) > STATS_STD_TOL * scale
        if bad_mean or bad_std:
            out.append({"dim": d, "recorded": [float(rm[d]), float(rs[d])], "train": [float(mean[d]), float(std[d])]})
    return out


GROUP_Z = 6.0  # a group's mean residual must sit this many standard errors from the rest
GROUP_EFFECT = 0.2  # and this far (in normalised action units, i.e. train stds)
GROUP_MIN_EPISODES = 3  # a group of fewer episodes is not judged


def group_offsets(episode_residuals: np.ndarray, groups: dict[str, list[int]]) -> list[dict]:
    """Groups whose episodes' mean residuals sit apart from every other episode's.

    ``episode_residuals`` is (episodes, A): each episode's mean of action - prediction in
    normalised units. A group is compared with the episodes outside it: the difference of
    means, in standard errors of the outside episodes' spread (median absolute deviation,
    robust to the group itself and to other offsets).
    """
    out = []
    n = len(episode_residuals)
    for name, members in sorted(groups.items()):
        inside = np.zeros(n, dtype=bool)
        inside[members] = True
        if inside.sum() < GROUP_MIN_EPISODES or (~inside).sum() < 4:
            continue
        rest = episode_residuals[~inside]
        centre = np.median(rest, axis=0)
        spread = 1.4826 * np.median(np.abs(rest - centre), axis=0)
        spread = np.maximum(spread, 1e-3)
        diff = episode_residuals[inside].mean(0) - centre
        z = diff / (spread / math.sqrt(inside.sum()) + spread / math.sqrt((~inside).sum()))
        hit = np.flatnonzero((np.abs(z) > GROUP_Z) & (np.abs(diff) > GROUP_EFFECT))
        if len(hit):
            out.append(
                {
                    "group": name,
                    "episodes": int(inside.sum()),
                    "dims": hit.tolist(),
                    "offset": [float(diff[d]) for d in hit],
                    "z": [float(z[d]) for d in hit],
                }
            )
    return out


# ---------------------------------------------------------------- BLAS threads


def _openblas():
    """numpy's bundled OpenBLAS (its thread setter), or None where numpy links another BLAS."""
    import ctypes
    import glob
    import os

    libs = os.path.join(os.path.dirname(os.path.dirname(np.__file__)), "numpy.libs")
    for path in sorted(glob.glob(os.path.join(libs, "libscipy_openblas*.so*"))):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get, put in (
            ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
            ("openblas_get_num_threads", "openblas_set_num_threads"),
        ):
            if hasattr(lib, get) and hasattr(lib, put):
                return getattr(lib, get), getattr(lib, put)
    return None


class one_blas_thread:
    """Run the small matrix products of training on one BLAS thread, then restore the count.

    A 128-wide network's products are too small to gain from threads, and a threaded BLAS on
    a busy machine is many times slower than one thread; one thread also sums in one order on
    every machine, so the numbers do not depend on the core count.
    """

    def __enter__(self):
        self._lib = _openblas()
        if self._lib is not None:
            self._before = int(self._lib[0]())
            self._lib[1](1)
        return self

    def __exit__(self, *exc):
        if self._lib is not None:
            self._lib[1](self._before)


# ---------------------------------------------------------------- reading and judging

Episodes = Sequence[tuple[np.ndarray, np.ndarray]]  # (state, action) frames of each episode
Scalers = tuple[Callable[[np.ndarray], np.ndarray], ...]  # state, state change, action

MAX_FRAMES = 200_000  # train + val frames read; beyond it, evenly spaced episodes of each split
GROUP_FIELDS = ("session_id", "operator_id")


@dataclass
class ProbeResult(StageResult):
    report: dict[str, Any]
    probe: dict[str, Any]
    out: Path | None = None
    cleaned: list[Path] = field(default_factory=list)


@dataclass(frozen=True)
class ProbeContext:
    root: str
    layout: Layout
    contract: Contract


def episode_vectors(ctx: ProbeContext, ref: EpisodeRef) -> dict[str, Any]:
    """One episode's (T, S) state, (T, A) action and group fields (runs in a worker)."""
    with open_episode(Path(ctx.root), ref, ctx.contract) as episode:
        missing = [p.path for p in ctx.layout.state + ctx.layout.action if p.path not in episode.arrays]
        if missing:
            return {"id": ref.id, "skip": f"no {', '.join(missing)}"}
        frames = episode.arrays[ctx.layout.state[0].path].frames
        if frames < 2 * MAX_SHIFT + 2:
            return {
                "id": ref.id,
                "skip": f"{frames} frames: too short for the probe (it needs {2 * MAX_SHIFT + 2})",
            }
        try:
            state = concat(episode, ctx.layout.state, frames)
            action = concat(episode, ctx.layout.action, frames)
        except ValueError as exc:  # keys of unequal length or shape: F102/S102's business
            return {"id": ref.id, "skip": f"state and action do not line up ({exc})"}
        if not (np.isfinite(state).all() and np.isfinite(action).all()):
            return {"id": ref.id, "skip": "non-finite values (V101)"}
        meta = metadata_of(episode)
        groups = {k: str(meta[k]) for k in GROUP_FIELDS if meta.get(k) is not None}
        return {"id": ref.id, "state": state, "action": action, "groups": groups}


def _finding(code: str, key: str | None, message: str, episode: str | None = None) -> dict[str, Any]:
    """A finding of the registered rule; stage_report applies the contract's rules: and --select/--ignore."""
    from democli.checks import emit

    return emit(code, message, episode=episode, key=key)


def _splits(inp: Input) -> dict[str, str]:
    return version_splits(
        inp, "the probe trains on train and evaluates on val", "run democli split (and normalize) first"
    )


def _stats(inp: Input) -> dict[str, Any] | None:
    path = inp.root / "stats.json"
    if not has_sidecar(inp.root, "stats.json"):
        return None
    try:
        stats = json.loads(read_sidecar(inp.root, "stats.json"))
        return stats if isinstance(stats.get("features"), dict) else None
    except ValueError as exc:
        raise InputError(f"{path} is not JSON: {exc}", hint="rerun democli normalize") from None


def _select(refs: list[EpisodeRef], frames: dict[str, int], cap: int) -> tuple[list[EpisodeRef], bool]:
    """Every ref when their frames fit in ``cap``; else evenly spaced refs of each split in id order."""
    total = sum(frames.get(r.id, 0) for r in refs)
    if total <= cap or total == 0:
        return refs, False
    keep = max(2, int(len(refs) * cap / total))
    return [refs[i] for i in every_nth(len(refs), keep)], True


def _parts(layout_parts: Iterable[Any]) -> list[tuple[str, int]]:
    return [(p.path, p.stop - p.start) for p in layout_parts]


def _rounded(values: Iterable[Any], digits: int = 6) -> list[Any]:
    return [None if v is None or not np.isfinite(v) else round(float(v), digits) for v in values]


def _analyse(
    c: Contract,
    layout: Layout,
    episodes: dict[str, list[dict[str, Any]]],
    stats: dict[str, Any] | None,
    cfg: Config,
    lag_tolerance: int,
) -> dict[str, Any]:
    train_eps = [(e["state"], e["action"]) for e in episodes["train"]]
    val = [(e["state"], e["action"]) for e in episodes["val"]]
    findings: list[dict[str, Any] | None] = []
    # What the train split itself says, beside what stats.json recorded.
    s_all = np.concatenate([s for s, _ in train_eps])
    a_all = np.concatenate([a for _, a in train_eps])
    features = stats.get("features", {}) if stats else {}
    normalisation: dict[str, Any] = {
        "stats": "stats.json" if stats else "absent: train-split moments used",
        "mismatch": {},
    }
    if stats is not None and stats.get("episodes") == "all":
        findings.append(
            _finding(
                "P103",
                None,
                "stats.json was computed over every episode, not the train "
                "split: validation data leaks into the normalisation",
            )
        )
    for parts, arr in ((layout.state, s_all), (layout.action, a_all)):
        for p in parts:
            if p.path not in features:
                continue
            mean, std = moments(arr[:, p.start : p.stop])
            bad = stats_mismatch(features[p.path], p.path, mean, std)
            if bad:
                normalisation["mismatch"][p.path] = bad
                dims = ", ".join(str(b["dim"]) for b in bad[:8]) + (" …" if len(bad) > 8 else "")
                first = bad[0]
                findings.append(
                    _finding(
                        "P103",
                        p.path,
                        (
                            f"stats.json's mean/std of {p.path} differ from the train split's in dimension {dims} "
                            f"(dimension {first['dim']}: recorded {first['recorded'][0]:.4g}/{first['recorded'][1]:.4g}, "
                            f"train {first['train'][0]:.4g}/{first['train'][1]:.4g}); rerun democli normalize"
                        )
                        if first["dim"] is not None
                        else f"stats.json's {p.path} has {first['recorded'][0]} dimensions, the train split {first['train'][0]}",
                    )
                )
    if stats is not None:
        sx = scaler_of(_parts(layout.state), features)
        sy = scaler_of(_parts(layout.action), features)
    else:
        sx, sy = (
            Scaler(m.astype(DTYPE), np.maximum(sd_, EPS).astype(DTYPE)) for m, sd_ in (moments(s_all), moments(a_all))
        )
    d_all = np.concatenate([np.diff(s, axis=0) for s, _ in train_eps if len(s) > 1])
    sd = Scaler(np.zeros(d_all.shape[1], DTYPE), np.maximum(d_all.astype(np.float64).std(0), 1e-6).astype(DTYPE))
    identity = (
        Scaler.identity(s_all.shape[1]),
        Scaler.identity(s_all.shape[1]),
        Scaler.identity(a_all.shape[1]),
    )

    def bc(eps: Episodes, scalers: Scalers, shift: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """BC inputs: the state and its change since the previous frame (an observation horizon of 2)."""
        fx, fd, fy = scalers
        x, y, owner = rows(
            [(np.concatenate([fx(s[1:]), fd(np.diff(s, axis=0))], axis=1), fy(a[1:])) for s, a in eps], shift
        )
        return x, y, owner

    # The lag is judged on delta actions: the command at t is what moves the state from t to t+1.
    # An absolute target leads the measured state by the controller's tracking delay, which the
    # scan measures but cannot tell from a recording offset.
    judged = [p for p in layout.action if getattr(c.keys.get(p.path), "action_type", None) == "delta"]
    cols = np.concatenate([np.arange(p.start, p.stop) for p in (judged or layout.action)])

    def inverse(eps: Episodes, shift: int) -> tuple[np.ndarray, np.ndarray]:
        """Inverse-dynamics inputs: the state and its next change, against the action ``shift`` away."""
        x, y, _ = rows(
            [(np.concatenate([sx(s[:-1]), sd(np.diff(s, axis=0))], axis=1), sy(a[:-1])[:, cols]) for s, a in eps], shift
        )
        return x, y

    x, y, _ = bc(train_eps, (sx, sd, sy))
    xv, yv, owner_v = bc(val, (sx, sd, sy))
    if len(x) == 0 or len(xv) == 0:
        raise InputError(
            "the train or val episodes are too short for the probe "
            f"(it needs over {2 * MAX_SHIFT + 2} frames per episode)"
        )
    with one_blas_thread():
        w, train_curve, val_curve = train(x, y, xv, yv, cfg, run=0)
        mean_y = y.astype(np.float64).mean(0)
        baseline = mse(np.broadcast_to(mean_y, yv.shape), yv)
        verdict_ = verdict(train_curve, val_curve, baseline)
        pred_v = predict(w, xv) if verdict_ != "diverged" else np.full_like(yv, np.nan)
        r2_ = r2(pred_v, yv, mean_y) if verdict_ != "diverged" else [None] * yv.shape[1]
        # The same network on the raw values: what normalisation buys.
        xr, yr, _ = bc(train_eps, identity)
        xrv, yrv, _ = bc(val, identity)
        _, raw_train, raw_val = train(xr, yr, xrv, yrv, cfg, run=1)
        raw_baseline = mse(np.broadcast_to(yr.astype(np.float64).mean(0), yrv.shape), yrv)
        raw_verdict = verdict(raw_train, raw_val, raw_baseline)
        # Temporal alignment: an inverse-dynamics probe (closed-form ridge) at each shift.
        scan = {}
        for k in range(-MAX_SHIFT, MAX_SHIFT + 1):
            xs, ys = inverse(train_eps, k)
            xsv, ysv = inverse(val, k)
            scan[k] = ridge_loss(xs, ys, xsv, ysv)
        xs, ys = inverse(train_eps, 0)
        xsv, ysv = inverse(val, 0)
        scan_baseline = mse(np.broadcast_to(ys.astype(np.float64).mean(0), ysv.shape), ysv)
        lag = best_shift(scan, scan_baseline, lag_tolerance)
        # Frame consistency: each group's mean residual against the other episodes'.
        all_eps = episodes["train"] + episodes["val"]
        xa, ya, owner = bc([(e["state"], e["action"]) for e in all_eps], (sx, sd, sy))
        offsets: list[dict[str, Any]] = []
        if verdict_ not in ("diverged", "no_better_than_baseline"):  # residuals of a policy that learnt
            resid = ya.astype(np.float64) - predict(w, xa)
            per_episode = np.stack(
                [
                    resid[owner == i].mean(0) if (owner == i).any() else np.zeros(resid.shape[1])
                    for i in range(len(all_eps))
                ]
            )
            groups: dict[str, list[int]] = {}
            for i, e in enumerate(all_eps):
                for fld, value in sorted(e["groups"].items()):
                    groups.setdefault(f"metadata/{fld}={value}", []).append(i)
            offsets = group_offsets(per_episode, groups)
            for g in offsets:
                g["source"] = "policy"
            # An observation key's level against what the other state keys predict (an end-effector
            # pose from the joints: forward kinematics), fitted on train in closed form.
            offsets += _observation_offsets(
                layout, [e["state"] for e in episodes["train"]], [e["state"] for e in all_eps], sx, groups, cfg
            )
    names = layout.action_names
    if verdict_ == "diverged":
        findings.append(
            _finding(
                "P102",
                None,
                f"training on normalised data diverged (train loss "
                f"{_fmt(train_curve[0])} -> {_fmt(train_curve[-1])}, best val "
                f"{_fmt(min(val_curve, default=float('nan')))}); check the "
                f"action normalisation and the units of each key",
            )
        )
    elif verdict_ == "no_better_than_baseline":
        findings.append(
            _finding(
                "P101",
                None,
                (
                    f"the policy's best val loss {min(val_curve):.4f} is no better than the mean action's {baseline:.4f}: "
                    f"the state does not predict the action (actions shuffled or misassigned across episodes?)"
                ),
            )
        )
    if lag and judged:
        way = "lag" if lag > 0 else "lead"
        findings.append(
            _finding(
                "T112",
                None,
                (
                    f"actions {way} observations by {abs(lag)} frame{'s' if abs(lag) != 1 else ''}: the inverse-dynamics "
                    f"probe's val loss is {scan[lag]:.4f} at shift {lag:+d} against {scan[0]:.4f} at 0"
                ),
            )
        )
    for g in offsets:
        who = f"{g['group'].split('/', 1)[1]} ({g['episodes']} episodes)"
        if g["source"] == "policy":
            dims = ", ".join(f"{names[d]} {o:+.2f}" for d, o in zip(g["dims"], g["offset"]))
            text = (
                f"{who}: the policy leaves a mean residual of {dims} (train stds) that no other episode "
                f"shares; check that group's calibration and frames"
            )
        else:
            dims = ", ".join(f"{g['names'][d]} {o:+.2f}" for d, o in zip(g["dims"], g["offset"]))
            text = (
                f"{who}: {g['source']} sits at {dims} (train stds) from what the other state keys predict, "
                f"unlike every other episode; check that group's calibration and frames"
            )
        findings.append(_finding("P104", g["group"], text))
    normalisation["unnormalised"] = {
        "train_loss": _rounded(raw_train),
        "val_loss": _rounded(raw_val),
        "baseline_val_loss": _rounded([raw_baseline])[0],
        "verdict": raw_verdict,
        "diverges_where_normalised_does_not": raw_verdict == "diverged" and verdict_ != "diverged",
    }
    return {
        "config": {
            "epochs": cfg.epochs,
            "hidden": [cfg.hidden, cfg.hidden],
            "batch": cfg.batch,
            "lr": cfg.lr,
            "inputs": "state and its change since the previous frame, normalised",
            "state": layout.state_names,
            "action": names,
        },
        "rows": {"train": int(len(x)), "val": int(len(xv))},
        "train_loss": _rounded(train_curve),
        "val_loss": _rounded(val_curve),
        "baseline_val_loss": _rounded([baseline])[0],
        "verdict": verdict_,
        "r2": dict(zip(names, _rounded(r2_, 4))),
        "alignment": {
            "val_loss_by_shift": {str(k): _rounded([v])[0] for k, v in scan.items()},
            "best_shift": lag,
            "baseline_val_loss": _rounded([scan_baseline])[0],
            "keys": [p.path for p in (judged or layout.action)],
            "judged": bool(judged),
            "note": None
            if judged
            else "no action key declares action_type: delta; the best shift "
            "is the absolute target's lead over the measured state "
            "(tracking delay), reported but not judged",
            "probe": "inverse dynamics (state, next state change) -> action, ridge",
            "tolerance": lag_tolerance,
        },
        "normalisation": normalisation,
        "groups": offsets,
        "findings": [f for f in findings if f is not None],
    }


def _observation_offsets(
    layout: Layout,
    train_states: list[np.ndarray],
    all_states: list[np.ndarray],
    sx: Scaler,
    groups: dict[str, list[int]],
    cfg: Config,
) -> list[dict[str, Any]]:
    """Groups whose level of one state key differs from what the other state keys predict."""
    out: list[dict[str, Any]] = []
    if len(layout.state) < 2:
        return out
    train_eps = np.concatenate([sx(s) for s in train_states])
    idx = every_nth(len(train_eps), cfg.scan_frames)
    for part in layout.state:
        own = np.arange(part.start, part.stop)
        rest = np.setdiff1d(np.arange(train_eps.shape[1]), own)
        fit = ridge_fit(random_features(train_eps[idx][:, rest], cfg.seed), train_eps[idx][:, own])
        per_episode = np.stack(
            [(sx(s)[:, own] - fit(random_features(sx(s)[:, rest], cfg.seed))).mean(0) for s in all_states]
        )
        for g in group_offsets(per_episode, groups):
            out.append({**g, "source": part.path, "names": list(part.names)})
    return out


def _fmt(v: float) -> str:
    return f"{v:.4g}" if np.isfinite(v) else "nan"


# ---------------------------------------------------------------- the stage


class ProbeStage(Stage[ProbeResult]):
    """Train the probe on the train split, evaluate on val; with -o, a version carrying
    reports/probe.json (the input's episodes and sidecars, linked)."""

    name = "probe"
    unread = "left out of the probe"
    map = episode_vectors

    def __init__(
        self,
        epochs: int = 50,
        seed: int = 0,
        backend: str = "numpy",
        max_frames: int = MAX_FRAMES,
        lag_tolerance: int = 0,
    ) -> None:
        self.epochs, self.seed, self.backend = epochs, seed, backend
        self.max_frames, self.lag_tolerance = max_frames, lag_tolerance

    def prepare(self, setup: Setup) -> None:
        """The contract's state and action, the version's train and val episodes, and the evenly
        spaced share of each split that fits in max_frames."""
        inp, c = setup.inp, setup.contract
        self.layout = layout_of(c)
        if not self.layout.state or not self.layout.action:
            raise UsageError(
                f"the contract {c.name} has no low-dimensional state or no action to train on",
                hint="name them in the contract's export: block (state: [...], action: [...])",
            )
        self.splits = _splits(inp)
        frames = {e["id"]: int(e.get("frames") or 0) for e in inp.version["episodes"]}
        by_split: dict[str, list[EpisodeRef]] = {}
        for ref in sorted(inp.refs, key=lambda r: r.id):
            if self.splits.get(ref.id) in ("train", "val"):
                by_split.setdefault(self.splits[ref.id], []).append(ref)
        if not by_split.get("train") or not by_split.get("val"):
            raise UsageError(
                f"{inp.root / 'splits.json'} needs train and val episodes; it has "
                f"{len(by_split.get('train', []))} train and {len(by_split.get('val', []))} val"
            )
        total = sum(frames.get(r.id, 0) for refs in by_split.values() for r in refs)
        chosen, self.sampled = {}, False
        for name, refs in by_split.items():
            share = max(1, int(self.max_frames * sum(frames.get(r.id, 0) for r in refs) / max(total, 1)))
            chosen[name], cut = _select(refs, frames, share)
            self.sampled = self.sampled or cut
        self.refs = sorted(chosen["train"] + chosen["val"], key=lambda r: r.id)

    def items(self, setup: Setup) -> list[EpisodeRef]:
        return self.refs

    def context(self, setup: Setup) -> ProbeContext:
        return ProbeContext(str(setup.inp.root), self.layout, setup.contract)

    def reduce(self, setup: Setup, results: Iterable[dict[str, Any]]) -> Outcome:
        skipped: dict[str, str] = {}
        episodes: dict[str, list[dict[str, Any]]] = {"train": [], "val": []}
        for r in results:
            if r.get("error"):  # F106, in setup.unread
                continue
            if r.get("skip"):
                skipped[r["id"]] = r["skip"]
            else:
                episodes[self.splits[r["id"]]].append(r)
        if not episodes["train"] or not episodes["val"]:
            raise InputError(
                f"no readable train or val episode in {setup.inp.root} to train the probe on",
                hint="democli validate names what is wrong with them",
            )
        cfg = Config(epochs=self.epochs, seed=self.seed, backend=self.backend)
        result = _analyse(setup.contract, self.layout, episodes, _stats(setup.inp), cfg, self.lag_tolerance)
        findings = list(setup.unread) + result.pop("findings")
        result.update(
            {
                "democli": __version__,
                "backend": self.backend,
                "seed": self.seed,
                "episodes": {
                    "train": len(episodes["train"]),
                    "val": len(episodes["val"]),
                    "skipped": dict(sorted(skipped.items())),
                    "sampled": self.sampled,
                    "max_frames": self.max_frames,
                },
            }
        )
        findings.sort(key=lambda f: (f["episode"] is not None, f["episode"] or "", f["code"], f["key"] or ""))
        options = {
            "epochs": self.epochs,
            "seed": self.seed,
            "backend": self.backend,
            "max_frames": self.max_frames,
            "lag_tolerance": self.lag_tolerance,
        }
        return Outcome(len(self.refs), findings, sections={"probe": result}, options=options)

    def report(self, setup: Setup, outcome: Outcome, make: Callable[..., dict[str, Any]]) -> dict[str, Any]:
        report = make(outcome.findings, outcome.checked, **outcome.sections)
        report["schema"] = 1  # reports/probe.json's own schema (docs/probe.md)
        return report

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> ProbeResult:
        return ProbeResult(report, outcome.sections["probe"])
