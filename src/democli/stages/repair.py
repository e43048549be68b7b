"""Safe repairs as pure array functions: quaternion renormalisation, idle trim, resampling.

Each returns the repaired arrays and a small JSON-able account of what changed, so clean
can record it per episode. None of them touches a file.
"""

from __future__ import annotations

import numpy as np

# Frames whose quaternion norm is this close to 1 are left bit-for-bit alone: float32 storage
# of a unit quaternion is off by ~1e-7, and rewriting an episode for that would be noise.
RENORM_EPSILON = 1e-5
# A raw stream of 4-vectors whose every row is this close to unit norm is a quaternion stream.
QUATERNION_STREAM_TOL = 0.01


def renormalize_quaternions(arr: np.ndarray, start: int, stop: int, tolerance: float) -> tuple[np.ndarray, dict]:
    """Renormalise the quaternion slice [start:stop) of a (T, D) array.

    Frames off unit norm by more than RENORM_EPSILON and at most ``tolerance`` are divided
    by their norm; a frame beyond ``tolerance`` (or of zero norm) is not a rotation, and
    ``beyond`` counts it so the caller drops the episode instead of hiding the fault.
    """
    q = arr[:, start:stop].astype(np.float64)
    norm = np.linalg.norm(q, axis=1)
    with np.errstate(invalid="ignore"):
        dev = np.abs(norm - 1.0)
    finite = np.isfinite(dev)
    beyond = finite & (dev > tolerance)
    fix = finite & (dev > RENORM_EPSILON) & ~beyond & (norm > 0)
    out = arr.copy()
    if fix.any():
        out[fix, start:stop] = (q[fix] / norm[fix, None]).astype(arr.dtype)
    return out, {
        "frames": int(fix.sum()),
        "max_deviation": float(dev[fix].max()) if fix.any() else 0.0,
        "beyond_tolerance": int(beyond.sum()),
    }


def idle_ends(idle: np.ndarray) -> tuple[int, int]:
    """(head, tail): idle frames to cut at each end, keeping one resting frame before the first
    motion and after the last, so the episode still starts and ends at rest."""
    n = len(idle)
    if n == 0 or idle.all():
        return 0, 0
    first = int(np.argmin(idle))  # first moving frame
    last = n - 1 - int(np.argmin(idle[::-1]))
    return max(0, first - 1), max(0, n - 2 - last)


def _interp_linear(t_src: np.ndarray, x: np.ndarray, t: np.ndarray) -> np.ndarray:
    flat = x.reshape(len(x), -1).astype(np.float64)
    out = np.empty((len(t), flat.shape[1]))
    for d in range(flat.shape[1]):
        out[:, d] = np.interp(t, t_src, flat[:, d])  # edges held: no extrapolation
    return out.reshape((len(t),) + x.shape[1:])


def _slerp(t_src: np.ndarray, q: np.ndarray, t: np.ndarray) -> np.ndarray:
    q = q.astype(np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    j = np.clip(np.searchsorted(t_src, t, side="right") - 1, 0, len(t_src) - 1)
    k = np.minimum(j + 1, len(t_src) - 1)
    span = t_src[k] - t_src[j]
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(span > 0, (t - t_src[j]) / span, 0.0)
    u = np.clip(u, 0.0, 1.0)
    a, b = q[j], q[k]
    dot = np.sum(a * b, axis=1)
    b = np.where(dot[:, None] < 0, -b, b)  # the short way round
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    sin = np.where(small, 1.0, np.sin(theta))
    wa = np.where(small, 1.0 - u, np.sin((1.0 - u) * theta) / sin)
    wb = np.where(small, u, np.sin(u * theta) / sin)
    out = wa[:, None] * a + wb[:, None] * b
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def stream_kind(data: np.ndarray) -> str:
    """image | quaternion | continuous: how a raw stream is brought onto the control clock."""
    if data.dtype.kind in "u" and data.ndim >= 3:
        return "image"
    if data.ndim == 2 and data.shape[1] == 4 and data.dtype.kind == "f" and len(data):
        with np.errstate(invalid="ignore"):
            dev = np.abs(np.linalg.norm(data.astype(np.float64), axis=1) - 1.0)
        if np.isfinite(dev).all() and dev.max() <= QUATERNION_STREAM_TOL:
            return "quaternion"
    return "continuous"


def resample_stream(t_src: np.ndarray, data: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """A raw stream on the control ticks ``t``: (values, source time of each value, account).

    Images take the nearest earlier frame (never one from the future); continuous signals are
    interpolated linearly and quaternions spherically between the two samples around a tick.
    The discrepancy of a tick is how far it is from the sample its value leans on: the frame
    used for images, the nearer of the two neighbours otherwise; the account holds the worst.
    """
    t_src = np.asarray(t_src, dtype=np.float64)
    order = np.argsort(t_src, kind="stable")
    t_src, data = t_src[order], data[order]
    kind = stream_kind(data)
    after = np.searchsorted(t_src, t, side="right")  # first sample after each tick
    earlier = np.clip(after - 1, 0, len(t_src) - 1)
    if kind == "image":
        values = data[earlier]
        source = t_src[earlier]
        discrepancy = np.abs(t - source)
    else:
        nxt = np.clip(after, 0, len(t_src) - 1)
        discrepancy = np.minimum(np.abs(t - t_src[earlier]), np.abs(t_src[nxt] - t))
        values = _slerp(t_src, data, t) if kind == "quaternion" else _interp_linear(t_src, data, t)
        values = values.astype(data.dtype if data.dtype.kind == "f" else np.float32)
        source = t.copy()
    return (
        values,
        source,
        {"kind": kind, "samples": int(len(t_src)), "worst_discrepancy_ms": round(float(discrepancy.max()) * 1000.0, 3)},
    )


def narrow(arr: np.ndarray, dtype: np.dtype) -> tuple[np.ndarray | None, float]:
    """``arr`` stored wider than declared (float64 where float32 was declared), cast down:
    (narrowed, the largest absolute rounding), or (None, inf) when a finite value is beyond
    the narrower type's range (it would become infinite: a fault, not a storage choice)."""
    with np.errstate(over="ignore", invalid="ignore"):
        out = arr.astype(dtype)
        finite = np.isfinite(arr)
        if (finite & ~np.isfinite(out)).any():
            return None, float("inf")
        diff = np.abs(out.astype(np.float64) - arr.astype(np.float64))
    worst = float(diff[finite].max()) if finite.any() else 0.0
    return out, worst


MAX_BRIDGE_PERIODS = 5.0  # the longest step (in control periods) the control resample may bridge by default


def control_grid(ts: np.ndarray, hz: float) -> np.ndarray:
    """The ticks ``ts[0] + i / hz`` from the first stamp to the last (within a microsecond)."""
    n = int(np.floor((ts[-1] - ts[0]) * hz + 1e-6)) + 1
    return ts[0] + np.arange(n, dtype=np.float64) / hz


def resample_key(
    t_src: np.ndarray, arr: np.ndarray, t: np.ndarray, how: str, quaternion: tuple[int, int] | None = None
) -> np.ndarray:
    """One key of the control stream on the ticks ``t``.

    ``how``: "linear" (continuous; a quaternion slice, when given, by slerp), "hold" (binary and
    discrete keys: the value of the nearest earlier sample, never one that did not happen) or
    "nearest" (images: the frame nearest in time). Edges are held, never extrapolated."""
    after = np.searchsorted(t_src, t, side="right")
    earlier = np.clip(after - 1, 0, len(t_src) - 1)
    if how == "hold":
        return arr[earlier]
    if how == "nearest":
        later = np.clip(after, 0, len(t_src) - 1)
        pick = np.where(np.abs(t_src[later] - t) < np.abs(t - t_src[earlier]), later, earlier)
        return arr[pick]
    out = _interp_linear(t_src, arr, t)
    if quaternion is not None:
        a, b = quaternion
        flat = arr.reshape(len(arr), -1)
        q = flat[:, a:b].astype(np.float64)
        norms = np.linalg.norm(q, axis=1)
        if np.isfinite(q).all() and (norms > 0).all():
            out = out.reshape(len(t), -1)
            out[:, a:b] = _slerp(t_src, q, t)
            out = out.reshape((len(t),) + arr.shape[1:])
    return out.astype(arr.dtype if arr.dtype.kind == "f" else np.float32)


def resample_control(
    ts: np.ndarray, hz: float, keys: dict[str, tuple[np.ndarray, str, tuple | None]], max_bridge_s: float
) -> tuple[np.ndarray | None, dict[str, np.ndarray], dict]:
    """Every key of the control stream onto the grid ``ts[0] + i / hz``: (ticks, values, account),
    or (None, {}, account with ``refused``) when a step is longer than ``max_bridge_s`` (a gap
    that long is missing data, not jitter: nothing is invented across it).

    ``keys``: path -> (array, how, quaternion slice or None). The account: source and new frame
    counts, the longest bridged step, and the worst discrepancy, the largest distance from a
    tick to the nearest source sample (what the interpolation leans on), in ms."""
    ts = np.asarray(ts, dtype=np.float64)
    steps = np.diff(ts)
    longest = float(steps.max()) if len(steps) else 0.0
    account = {"frames_before": int(len(ts)), "longest_step_s": round(longest, 6)}
    if longest > max_bridge_s:
        i = int(np.argmax(steps))
        account["refused"] = (
            f"a step of {longest:.3f} s after frame {i} is longer than the {max_bridge_s:g} s the resample may bridge"
        )
        return None, {}, account
    t = control_grid(ts, hz)
    after = np.searchsorted(ts, t, side="right")
    earlier = np.clip(after - 1, 0, len(ts) - 1)
    later = np.clip(after, 0, len(ts) - 1)
    nearest = np.minimum(np.abs(t - ts[earlier]), np.abs(ts[later] - t))
    values = {path: resample_key(ts, arr, t, how, q) for path, (arr, how, q) in sorted(keys.items())}
    account.update(
        {"frames_after": int(len(t)), "hz": hz, "worst_discrepancy_ms": round(float(nearest.max()) * 1000.0, 3)}
    )
    return t, values, account


def retime(ts: np.ndarray, hz: float) -> tuple[np.ndarray, dict]:
    """Timestamps rebuilt from the frame index at the declared rate: ``ts[0] + i / hz``. For a
    clock that ran regularly at another rate while the rows were on the declared one (one row
    per video frame). The account: the measured and declared rates and the largest shift."""
    ts = np.asarray(ts, dtype=np.float64)
    new = ts[0] + np.arange(len(ts), dtype=np.float64) / hz
    d = np.diff(ts)
    measured = 1.0 / float(np.median(d)) if len(d) and np.median(d) > 0 else None
    return new, {
        "measured_hz": round(measured, 4) if measured else None,
        "hz": hz,
        "max_shift_s": round(float(np.abs(new - ts).max()), 6),
    }
