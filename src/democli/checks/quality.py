"""Q1xx: per-episode motion quality."""

from __future__ import annotations

from democli.checks import smoothing
from democli.checks.base import frames_text, rule, run_hits
from democli.checks.view import EpisodeView


@rule("Q101", "quality.jerk", "warning")
def jerk(view: EpisodeView):
    """The end effector's jerk exceeds ``quality.max_jerk`` (m/s³).

    Computed on the real timestamps after the documented smoothing (a Gaussian of 45 ms
    on a uniform resampling: motion below about 3 Hz kept, sensor noise removed), so
    sub-millimetre noise and timestamp jitter do not fire it; a tracking glitch that
    teleports the end effector does.
    """
    import numpy as np

    ts = view.clean_timestamps
    if ts is None:
        return
    for path, pos in view.positions():
        if not np.isfinite(pos).all():
            continue
        j = smoothing.jerk_magnitude(ts, pos, view.grid, view.on_grid(path, pos))
        limit = view.contract.max_jerk

        def describe(a: int, b: int, j=j, path=path, limit=limit) -> str:
            return f"jerk of {path} up to {float(j[a : b + 1].max()):.0f} m/s³ at {frames_text(a, b)} (limit {limit:g})"

        yield from run_hits(path, j > limit, describe)
