"""probe: a behaviour-cloning policy trained as the dataset's last check (docs/probe.md).

Pure numpy: a 2-layer MLP (two hidden layers, ReLU) from the low-dimensional state to the
action, trained with Adam on mean squared error in normalised units, full determinism from
a seed (weights and minibatch order come from ``numpy.random.default_rng([seed, ...])``).
torch, where importable, runs the same network from the same initial weights and batches
(``backend="torch"``).

Episodes are (T, S) state and (T, A) action arrays. A probe row pairs the state at frame t
with the action at t + k; every shift k of the scan uses the same frames t (those with
t - MAX_SHIFT >= 0 and t + MAX_SHIFT < T), so their losses compare like with like.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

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
