"""T1xx: the clocks — control ticks, capture times, raw streams, and idle time."""

from __future__ import annotations

from typing import TYPE_CHECKING

from democli.checks import smoothing
from democli.checks.base import Finding, Hit, dataset_rule, frames_text, rule, run_hits, runs
from democli.checks.view import EpisodeView

if TYPE_CHECKING:
    import numpy as np

IDLE_SPEED = 0.005  # m/s: below this the end effector is at rest
IDLE_COMMAND = 0.02  # share of a delta action's half-range that still counts as "no command"
RATE_TOLERANCE = 0.25  # median period may differ from 1/control_hz by this share
RATE_MISMATCH = 0.03  # a regular clock this far from control_hz runs at another rate (T109, T111)
REGULAR_STEP = 1.5  # every step within this many median steps: a regular clock, no drops
GRID_SHARE = 0.25  # a frame further than this share of a period from the control grid is off it


def clock_verdict(timestamps, hz: float, max_gap_periods: float) -> dict | None:
    """The one clock policy, shared by validate's T rules, clean's resample / retime decision and
    export's refusal: None when the episode is on the ``hz`` grid, else
    ``{"code", "frames", "message", "repair"}`` with ``repair`` the clean repair that puts it
    there ("retime", "resample") or None when none can (a clock that goes backwards).

    In order: T101 a non-finite or non-increasing stamp (no repair); T108 a regular clock (no
    step over REGULAR_STEP median steps) more than RATE_TOLERANCE from ``hz`` (recorded at
    another rate: no safe repair); T109 a regular clock more than RATE_MISMATCH from ``hz``:
    the stamps are wall-clock while the rows are on the declared clock (retime from the frame
    index); T102 a step longer than ``max_gap_periods`` periods; T110 a frame further than a
    quarter period from the grid ``c + i / hz``, ``c`` the median offset of the frames from it
    (anchoring at the first frame would let its own jitter count twice): both resample.
    """
    import numpy as np

    ts = np.asarray(timestamps, dtype=np.float64)
    if len(ts) < 2:
        return None
    steps = np.diff(ts)
    with np.errstate(invalid="ignore"):
        backward = ~np.isfinite(ts[1:]) | ~np.isfinite(ts[:-1]) | (steps <= 0)
    if backward.any():
        i = int(np.flatnonzero(backward)[0])
        return {
            "code": "T101",
            "frames": [i, i + 1],
            "repair": None,
            "message": f"timestamps do not increase at frame {i + 1}",
        }
    period = 1.0 / hz
    measured = rate_of(ts)
    # Every step is finite and positive here, every offset below finite: finite_median is
    # np.median bit for bit at a fraction of its cost.
    regular = steps.max() <= REGULAR_STEP * smoothing.finite_median(steps)
    if measured is not None and regular and abs(measured / hz - 1.0) > RATE_TOLERANCE:
        return {
            "code": "T108",
            "frames": [0, len(ts) - 1],
            "repair": None,
            "message": f"the control rate is {measured:.2f} Hz; the contract says {hz:g} Hz (no repair: "
            f"fix the contract's control_hz, or drop the episode)",
        }
    if measured is not None and regular and abs(measured / hz - 1.0) > RATE_MISMATCH:
        return {
            "code": "T109",
            "frames": [0, len(ts) - 1],
            "repair": "retime",
            "message": f"the timestamps run at {measured:.2f} Hz in regular steps where the clock is "
            f"{hz:g} Hz: every frame is there, the stamps are on another clock",
        }
    gap = np.flatnonzero(steps > max_gap_periods * period)
    if len(gap):
        i = int(gap[0])
        return {
            "code": "T102",
            "frames": [i, i + 1],
            "repair": "resample",
            "message": f"a gap of {steps[i]:.4g} s after frame {i} (over {max_gap_periods:g} periods at {hz:g} Hz)",
        }
    offset = ts - np.arange(len(ts)) * period
    dev = np.abs(offset - smoothing.finite_median(offset))
    bad = np.flatnonzero(dev > GRID_SHARE * period)
    if len(bad):
        i, j = int(bad[0]), int(bad[-1])
        span = f"frame {i} is" if i == j else f"{len(bad)} frames in {i}-{j} are up to"
        return {
            "code": "T110",
            "frames": [i, j],
            "repair": "resample",
            "message": f"{span} {dev[bad].max():.4g} s off the {hz:g} Hz clock (more than a quarter period)",
        }
    return None


def rate_of(ts) -> float | None:
    """The median rate of a clock's positive finite steps, or None."""
    import numpy as np

    d = np.diff(np.asarray(ts, dtype=np.float64))
    d = d[np.isfinite(d) & (d > 0)]
    return None if d.size == 0 else 1.0 / smoothing.finite_median(d)


def _verdict(view: EpisodeView) -> dict | None:
    """``clock_verdict`` of the view's timestamps, computed once per episode for T103, T109, T110."""
    cache = view.memo
    if "clock_verdict" not in cache:
        ts = view.timestamps
        cache["clock_verdict"] = (
            None if ts is None else clock_verdict(ts, view.contract.control_hz, view.contract.max_gap_periods)
        )
    return cache["clock_verdict"]


def _regular_other_rate(view: EpisodeView) -> bool:
    verdict = _verdict(view)
    return verdict is not None and verdict["code"] == "T109"


@rule("T101", "time.not_increasing", "error")
def not_increasing(view: EpisodeView):
    """Control timestamps do not strictly increase (a repeated or backward tick).

    A clock reset, two recorders merged out of order, or a frozen clock. Frames are those
    whose timestamp is not after the previous one.
    """
    import numpy as np

    ts = view.timestamps
    if ts is None or len(ts) < 2:
        return
    mask = np.zeros(len(ts), dtype=bool)
    with np.errstate(invalid="ignore"):
        mask[1:] = np.diff(ts) <= 0
    yield from run_hits(
        "timestamps",
        mask,
        lambda a, b: f"timestamps do not increase at {frames_text(a, b)} ({ts[a]:.4f} s after {ts[a - 1]:.4f} s)",
    )


@rule("T102", "time.gap", "warning")
def gap(view: EpisodeView):
    """A step between control timestamps is longer than ``timestamps.max_gap_periods`` periods.

    Frames [i-1, i] are the two ticks around the gap. A step right after a
    non-increasing one is part of that T101 finding and not judged again here.
    """
    import numpy as np

    ts = view.timestamps
    if ts is None or len(ts) < 2:
        return
    limit = view.contract.max_gap_periods * view.period
    d = np.diff(ts)
    with np.errstate(invalid="ignore"):
        after_backstep = np.concatenate(([False], d[:-1] <= 0))
        ends = np.zeros(len(ts), dtype=bool)
        ends[1:] = (d > limit) & ~after_backstep
    for a, b in runs(ends):
        first, last = a - 1, b
        longest = float(d[a - 1 : b].max())
        yield Hit(
            "timestamps",
            f"gap of {longest:.3f} s ({longest / view.period:.1f} periods; limit "
            f"{view.contract.max_gap_periods:g}) at {frames_text(first, last)}",
            (first, last),
        )


@rule("T103", "time.frame_drop", "error")
def frame_drop(view: EpisodeView):
    """More frames are missing than ``quality.max_frame_drop`` allows: the frame count is short of
    duration × control_hz + 1.

    A recorder that could not keep up drops ticks; the policy then learns from a world
    that moves in jumps. Expected frames are round(duration × rate) + 1. A clock that runs
    regularly at another rate (T109) has dropped nothing and is not judged here.
    """
    drop = _frame_drop(view)
    if drop is not None:
        missing, expected = drop
        yield Hit(
            "timestamps",
            f"{missing} of {expected} expected frames are missing "
            f"({missing / expected:.1%}; limit {view.contract.max_frame_drop:.1%})",
        )


def _frame_drop(view: EpisodeView) -> tuple[int, int] | None:
    """(missing, expected) when more frames are missing than ``quality.max_frame_drop`` allows."""
    import numpy as np

    ts = view.timestamps
    if ts is None or len(ts) < 2 or not np.isfinite(ts[[0, -1]]).all() or _regular_other_rate(view):
        return None  # a regular clock at another rate drops nothing: T109 names it
    expected = int(round((ts[-1] - ts[0]) * view.contract.control_hz)) + 1
    missing = expected - len(ts)
    if expected > 0 and missing / expected > view.contract.max_frame_drop:
        return missing, expected
    return None


@rule("T104", "time.duration", "warning")
def duration(view: EpisodeView):
    """The episode is shorter or longer than the contract's ``duration_s`` bounds.

    A two-second pick-and-place is usually a false start; a ten-minute one, a recording
    left running.
    """
    import numpy as np

    ts = view.timestamps
    c = view.contract
    if ts is None or len(ts) < 2 or not np.isfinite(ts[[0, -1]]).all():
        return
    dur = float(ts[-1] - ts[0])
    if c.duration_min is not None and dur < c.duration_min:
        yield Hit("timestamps", f"episode lasts {dur:.2f} s, under the minimum {c.duration_min:g} s")
    if c.duration_max is not None and dur > c.duration_max:
        yield Hit("timestamps", f"episode lasts {dur:.2f} s, over the maximum {c.duration_max:g} s")


@rule("T105", "time.capture_skew", "warning")
def capture_skew(view: EpisodeView):
    """A sample's capture time (``/observation_timestamps/<key>``) is further from its control tick
    than ``timestamps.max_sync_skew_ms``.

    The image paired with an action was taken at another moment than the state; a policy
    learns a lag that is not in the robot.
    """
    import numpy as np

    ts = view.timestamps
    if ts is None:
        return
    limit = view.contract.max_sync_skew_ms / 1000.0
    for path in view.episode.paths("observation_timestamps"):
        if not view.length_ok(path) or view.episode.arrays[path].frame_shape != ():
            continue
        cap = view.read(path)
        if cap is None:
            continue
        skew = cap.astype(np.float64) - ts
        with np.errstate(invalid="ignore"):
            bad = np.abs(skew) > limit

        def describe(a: int, b: int, skew=skew, path=path) -> str:
            worst = float(np.nanmax(np.abs(skew[a : b + 1]))) * 1000
            return (
                f"capture time of {path.split('/', 1)[1]} is up to {worst:.1f} ms off the control tick at "
                f"{frames_text(a, b)} (limit {limit * 1000:g} ms)"
            )

        yield from run_hits(path, bad, describe)


@rule("T106", "time.raw_gap", "warning")
def raw_gap(view: EpisodeView):
    """A raw stream (``/raw/<stream>``) has a gap over ``timestamps.max_gap_periods`` of its own
    median period.

    Frames are the stream's own sample indices [j-1, j] around the gap. A force sensor
    or a camera that stalled leaves the resampled signal interpolating over nothing.
    """
    import numpy as np

    for stream in view.episode.raw_streams():
        path = f"raw/{stream}/timestamps"
        info = view.episode.arrays.get(path)
        if info is None or info.frame_shape != () or info.frames < 3:
            continue
        rts = view.read(path)
        if rts is None:
            continue
        d = np.diff(rts.astype(np.float64))
        positive = d[d > 0]
        if positive.size == 0:
            continue
        period = float(np.median(positive))
        ends = np.zeros(len(rts), dtype=bool)
        with np.errstate(invalid="ignore"):
            ends[1:] = d > view.contract.max_gap_periods * period
        for a, b in runs(ends):
            longest = float(d[a - 1 : b].max())
            yield Hit(
                f"raw/{stream}",
                f"raw/{stream} has a gap of {longest * 1000:.0f} ms "
                f"({longest / period:.1f} of its {period * 1000:.1f} ms periods) at samples "
                f"{a - 1}-{b}",
                (a - 1, b),
            )


def _no_command(view: EpisodeView, n: int) -> np.ndarray:
    """Frames where no action commands a change: deltas near zero, absolute or binary targets unchanged."""
    import numpy as np

    quiet = np.ones(n, dtype=bool)
    for path, spec in view.value_keys():
        if not path.startswith("actions/"):
            continue
        a = view.values(path)
        if a is None:
            continue
        span = (spec.range[1] - spec.range[0]) if spec is not None and spec.range else 2.0
        if spec is not None and spec.action_type == "delta" and spec.kind == "continuous":
            with np.errstate(invalid="ignore"):
                quiet &= (np.abs(a) <= IDLE_COMMAND * span / 2).all(axis=1)
        else:
            change = np.zeros(n, dtype=bool)
            with np.errstate(invalid="ignore"):
                change[1:] = (np.abs(np.diff(a, axis=0)) > 1e-3 * span).any(axis=1)
            quiet &= ~change
    return quiet


def idle_mask(view: EpisodeView) -> np.ndarray | None:
    """Idle frames as T107 defines them (shared with clean's trim and filter's pause metrics):
    the end effector slower than IDLE_SPEED and no commanded change. None without clean
    timestamps or with non-finite positions; with no positions, commands alone decide."""
    import numpy as np

    ts = view.clean_timestamps
    if ts is None:
        return None
    still = np.ones(len(ts), dtype=bool)
    for _path, pos in view.positions():
        if not np.isfinite(pos).all():
            return None
        still &= smoothing.speed(ts, pos, grid=view.grid, resampled=view.on_grid(_path, pos)) < IDLE_SPEED
    return still & _no_command(view, len(ts))


@rule("T107", "time.idle_pause", "warning")
def idle_pause(view: EpisodeView):
    """The robot is idle for longer than ``quality.max_pause_s``: no motion and no commanded change.

    Idle means the end effector (``quality.position``) moves slower than 5 mm/s, measured
    over a 0.5 s window, while no action commands anything: delta actions within 2% of
    their half-range of zero, absolute and binary actions unchanged. Long idle stretches
    teach a policy to stall.
    """
    import numpy as np

    ts = view.clean_timestamps
    idle = idle_mask(view)
    if idle is None:
        return
    long_runs = [(a, b) for a, b in runs(idle) if ts[b] - ts[a] > view.contract.max_pause_s]
    mask = np.zeros(len(ts), dtype=bool)
    for a, b in long_runs:
        mask[a : b + 1] = True
    yield from run_hits(
        None,
        mask,
        lambda a, b: f"idle for {ts[b] - ts[a]:.1f} s at {frames_text(a, b)} (limit {view.contract.max_pause_s:g} s)",
    )


@rule("T108", "time.control_rate", "warning")
def control_rate(view: EpisodeView):
    """The median control period differs from 1 / ``control_hz`` by more than 25%.

    An episode recorded at 30 Hz in a 10 Hz dataset would be exported three times too slow.
    """
    import numpy as np

    ts = view.timestamps
    if ts is None or len(ts) < 3:
        return
    d = np.diff(ts)
    d = d[np.isfinite(d) & (d > 0)]
    if d.size == 0:
        return
    rate = 1.0 / smoothing.finite_median(d)
    hz = view.contract.control_hz
    if abs(rate / hz - 1.0) > RATE_TOLERANCE:
        yield Hit("timestamps", f"the control rate is {rate:.2f} Hz; the contract says {hz:g} Hz")


@rule("T109", "time.other_clock", "warning")
def other_clock(view: EpisodeView):
    """The timestamps advance in regular steps at a rate 3% to 25% from ``control_hz``.

    Every step is within 1.5 median steps, so no frame is missing: the rows are on the declared
    clock (one per video frame in a LeRobot dataset) and the stamps are wall-clock, e.g. 18 Hz
    stamps in a 20 Hz dataset. Not frame drops (T103 stays quiet); ``clean --repair retime``
    rebuilds the stamps from the frame index at the declared rate. A rate more than 25% off is
    T108's (an episode recorded at another rate), which no repair fixes.
    """
    ts = view.timestamps
    if ts is None:
        return
    verdict = _verdict(view)
    if verdict is None or verdict["code"] != "T109":
        return
    videos = sorted(p for p, info in view.episode.arrays.items() if getattr(info, "compression", None) == "video")
    one_to_one = f"; its {len(ts)} rows match the frames of {', '.join(videos)} one to one" if videos else ""
    yield Hit(
        "timestamps",
        verdict["message"] + one_to_one + "; clean --repair retime rebuilds them",
        tuple(verdict["frames"]),
    )


@rule("T110", "time.off_grid", "warning")
def off_grid(view: EpisodeView):
    """A frame lies more than a quarter period from the control grid ``c + i / control_hz``.

    ``c`` is the median offset of the frames from the grid. Wall-clock stamps that jitter
    (steps of 0.06-0.27 s at a declared 10 Hz) drift off the grid an export writes (frame ``i`` at
    ``i / control_hz``); export refuses such an episode. ``clean --repair resample`` brings state
    and action onto the grid (linear, slerp for quaternions, hold for binary keys, the nearest frame
    for images). Not raised where T101, T102, T103 or T109 already name the clock.
    """
    ts = view.timestamps
    if ts is None:
        return
    verdict = _verdict(view)
    if verdict is not None and verdict["code"] == "T110" and _frame_drop(view) is None:
        yield Hit(
            "timestamps", verdict["message"] + "; clean --repair resample puts it on the grid", tuple(verdict["frames"])
        )


def _rate_merge(merged, partial):
    """Per episode (its median rate, the declared rate): kept as a sorted list (order-free), each
    partial put in its place: re-sorting every partial so far on each merge was quadratic in the
    episodes (0.2 ms an episode of the driver's time at 2,000)."""
    import bisect

    merged = [] if merged is None else merged if isinstance(merged, list) else sorted(merged)
    if partial:
        bisect.insort(merged, tuple(partial))
    return merged


def _rate_finish(merged, contract, severity):
    import numpy as np

    rates = [r for r, _hz in (merged or ())]
    if len(rates) < 1:
        return
    rate = float(np.median(rates))
    hz = merged[0][1]
    if abs(rate / hz - 1.0) > RATE_MISMATCH:
        yield Finding(
            "T111",
            severity,
            None,
            "timestamps",
            None,
            f"the data's median rate is {rate:.2f} Hz over {len(rates)} episodes; the contract "
            f"(and a LeRobot dataset's info.json fps) declares {hz:g} Hz",
        )


@dataset_rule("T111", "time.declared_rate", "warning", merge=_rate_merge, finish=_rate_finish)
def declared_rate(view: EpisodeView):
    """The median of the episodes' median rates differs from ``control_hz`` by more than 3%.

    The declared rate (LeRobot ``info.json`` ``fps``, carried into the contract) and the data
    disagree across the dataset: either the stamps are on another clock (T109 per episode) or
    the declaration is wrong. Said once per dataset, with both rates.
    """
    ts = view.timestamps
    if ts is None or len(ts) < 3:
        return None
    rate = rate_of(ts)
    return None if rate is None else (round(rate, 9), float(view.contract.control_hz))
