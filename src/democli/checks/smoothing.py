"""Smoothing and derivatives on real (jittered) timestamps, shared by the time and quality rules.

Jerk is a third derivative: on raw samples it measures sensor noise, not motion. The
documented smoothing (docs/rules.md): positions are linearly resampled onto a uniform grid
fitted to the frames' own clock (see ``uniform_grid``), then filtered with a Gaussian of sigma = 45 ms, whose gain
is 0.71 (-3 dB) at 3 Hz and under 0.05 at 8 Hz — human arm motion in teleoperation lives
below about 3 Hz. Derivatives are finite differences on that grid; results are mapped back
to the original frames by nearest grid point.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

SMOOTHING_SIGMA_S = 0.045


def gaussian_smooth(x: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Gaussian filter along axis 0 with edge values held, so a trajectory at rest stays at rest."""
    import numpy as np

    if sigma_samples <= 0.05 or len(x) < 2:
        return x.copy()
    radius = max(1, int(np.ceil(4 * sigma_samples)))
    k = np.arange(-radius, radius + 1, dtype=np.float64)
    kernel = np.exp(-0.5 * (k / sigma_samples) ** 2)
    kernel /= kernel.sum()
    padded = np.concatenate([np.repeat(x[:1], radius, axis=0), x, np.repeat(x[-1:], radius, axis=0)])
    out = np.empty_like(x, dtype=np.float64)
    for d in range(x.shape[1]):
        out[:, d] = np.convolve(padded[:, d], kernel, mode="valid")
    return out


def finite_median(x: np.ndarray) -> float:
    """np.median of a non-empty 1-D array of finite values, bit for bit, at a fraction of its
    overhead on the few hundred values of an episode (every episode pays it twice)."""
    import numpy as np

    s = np.sort(x)
    n = len(s)
    return float((s[(n - 1) // 2] + s[n // 2]) / 2)


def uniform_grid(t: np.ndarray) -> tuple[np.ndarray, float]:
    """A uniform grid that sits on the frames: each frame's tick number (dropped ticks counted)
    is fitted against its time by least squares, so the grid neither drifts nor falls between
    frames; a one-frame spike stays on one grid point instead of being split over two."""
    import numpy as np

    step = finite_median(np.diff(t))
    ticks = np.rint((t - t[0]) / step)
    if len(t) >= 3 and np.ptp(ticks) > 0:
        # The least-squares line t = start + step * tick, in closed form (np.polyfit's general
        # solver costs more than the rest of the grid).
        dk, dt = ticks - ticks.mean(), t - t.mean()
        step = float(dk @ dt / (dk @ dk))
        start = float(t.mean() - step * ticks.mean())
    else:
        start = t[0]
    n = int(ticks[-1]) + 1
    return start + step * np.arange(n), float(step)


def resample(t: np.ndarray, x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    import numpy as np

    return np.stack([np.interp(grid, t, x[:, d]) for d in range(x.shape[1])], axis=1)


def to_frames(t: np.ndarray, grid: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Values on the grid, looked up at each original frame's nearest grid point."""
    import numpy as np

    idx = np.clip(np.rint((t - grid[0]) / (grid[1] - grid[0])).astype(np.int64), 0, len(grid) - 1)
    return values[idx]


Grid = tuple  # (grid points, step) as uniform_grid returns them


def smoothed(
    t: np.ndarray, x: np.ndarray, grid: Grid | None = None, resampled: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    points, dt = grid if grid is not None else uniform_grid(t)
    xs = resampled if resampled is not None else resample(t, x, points)
    return points, gaussian_smooth(xs, SMOOTHING_SIGMA_S / dt), dt


def jerk_magnitude(
    t: np.ndarray, x: np.ndarray, grid: Grid | None = None, resampled: np.ndarray | None = None
) -> np.ndarray:
    """|d³x/dt³| per original frame, after the documented smoothing; zeros when too short.

    ``grid`` is ``uniform_grid(t)`` when the caller already has it (it is the costly part), and
    ``resampled`` is ``resample(t, x, grid[0])`` when the caller has that (the idle rule needs it too)."""
    import numpy as np

    if len(t) < 5:
        return np.zeros(len(t))
    grid, xs, dt = smoothed(t, x, grid, resampled)
    if len(grid) < 5:
        return np.zeros(len(t))
    # A centred third difference over 4 samples sits between samples i+1 and i+2; assign it to both.
    d3 = np.diff(xs, n=3, axis=0) / dt**3
    mag = np.linalg.norm(d3, axis=1)
    on_grid = np.zeros(len(grid))
    on_grid[1:-2] = mag
    on_grid[2:-1] = np.maximum(on_grid[2:-1], mag)
    return to_frames(t, grid, on_grid)


def speed(
    t: np.ndarray,
    x: np.ndarray,
    window_s: float = 0.5,
    grid: Grid | None = None,
    resampled: np.ndarray | None = None,
) -> np.ndarray:
    """Speed per frame as displacement over a window of about ``window_s``: robust to sensor noise.
    ``grid`` and ``resampled`` as for ``jerk_magnitude``."""
    import numpy as np

    if len(t) < 2:
        return np.zeros(len(t))
    grid, dt = grid if grid is not None else uniform_grid(t)
    xs = resampled if resampled is not None else resample(t, x, grid)
    half = max(1, int(round(window_s / dt / 2)))
    ahead = np.concatenate([xs[half:], np.repeat(xs[-1:], half, axis=0)])
    behind = np.concatenate([np.repeat(xs[:1], half, axis=0), xs[:-half]])
    v = np.linalg.norm(ahead - behind, axis=1) / (2 * half * dt)
    return to_frames(t, grid, v)
