"""Fault kinds, the spec that chooses them, and their injection with ground truth.

Each kind breaks exactly one rule. Where a naive injection would also break a second
rule, the episode is generated so that it does not: a removed frame never leaves a gap
over the limit, an inserted pause starts and ends at rest, a shortened episode is a
clean motion cut short. The ground truth a kind reports (code, key, frames) is the
finding the checks must produce; frames are 0-based inclusive control-frame indices
into the arrays as stored.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from ..errors import UsageError
from .episode import Episode

# kind -> (rule code, finding key); in the order the spec documents them.
_KINDS: dict[str, tuple[str, str | None]] = {
    "corrupt": ("F101", None),
    "empty": ("F102", None),
    "external_link": ("F103", "observations/joint_positions"),
    "unequal_length": ("F104", "actions/gripper"),
    "missing_key": ("S101", "actions/gripper"),
    "wrong_shape": ("S102", "observations/joint_positions"),
    "wrong_dtype": ("S103", "observations/joint_positions"),
    "unexpected_key": ("S104", "observations/extra_sensor"),
    "nan": ("V101", "actions/delta_ee"),
    "out_of_range": ("V102", "observations/joint_positions"),
    "saturation": ("V103", "actions/delta_ee"),
    "quaternion_scale": ("V104", "observations/ee_pose"),
    "quaternion_invalid": ("V105", "observations/ee_pose"),
    "not_increasing": ("T101", "timestamps"),
    "gap": ("T102", "timestamps"),
    "frame_drop": ("T103", "timestamps"),
    "duration": ("T104", "timestamps"),
    "capture_skew": ("T105", "observation_timestamps/image_wrist"),
    "raw_gap": ("T106", "raw/wrist_force"),
    "idle_pause": ("T107", None),
    "control_rate": ("T108", "timestamps"),
    "jerk": ("Q101", "observations/ee_pose"),
    "metadata_invalid": ("M101", "metadata"),
    "metadata_missing": ("M102", "metadata/operator_id"),
    "metadata_not_allowed": ("M103", "metadata/task_variant"),
}

FAULT_KINDS: dict[str, str] = {kind: code for kind, (code, _) in _KINDS.items()}
DEFAULT_RATE = 0.03
# Frames a check may reasonably place a finding off by: a pause's edges blur into the slow
# ends of the moves around it; a smoothed jerk spike spreads over its neighbours.
TOLERANCE = {"idle_pause": 3, "jerk": 3}

GAP_MIN_FRAMES = 125  # 2 lost frames stay under the 2% drop limit
FRAME_DROP_SHARE = 0.08
DURATION_FRAMES = 15
FAST_HZ = 30.0
RAW_GAP_SAMPLES = 30
# Clock jitter forced on the two neighbours of a removed (or repeated) frame, so the
# interval that spans it is at most 2·period − 2 ms, never over the 2.0-period limit.
_NEIGHBOUR_JITTER = (0.001, 0.002)
_FAULT_KEY = 1  # spawn key of the stream that assigns faults to episodes


# What a real collection campaign looks like: most episodes are fine, timing and operator
# faults are the common ones, broken files and schema slips are rare. About 1 in 5 faulty.
REALISTIC = {
    "corrupt": 0.005,
    "empty": 0.005,
    "external_link": 0.0025,
    "unequal_length": 0.005,
    "missing_key": 0.005,
    "wrong_shape": 0.0025,
    "wrong_dtype": 0.005,
    "unexpected_key": 0.01,
    "nan": 0.01,
    "out_of_range": 0.01,
    "saturation": 0.015,
    "quaternion_scale": 0.01,
    "quaternion_invalid": 0.005,
    "not_increasing": 0.005,
    "gap": 0.02,
    "frame_drop": 0.015,
    "duration": 0.01,
    "capture_skew": 0.02,
    "raw_gap": 0.01,
    "idle_pause": 0.03,
    "control_rate": 0.005,
    "jerk": 0.01,
    "metadata_invalid": 0.005,
    "metadata_missing": 0.01,
    "metadata_not_allowed": 0.01,
}


def parse_faults(spec: str) -> dict[str, float]:
    """``none`` | ``all`` | ``realistic`` | ``kind=rate,kind=rate`` | ``kind,kind`` → {kind: rate}.

    ``realistic`` gives every kind at a rate like a real campaign's (REALISTIC, ~23% faulty).

    ``all`` gives every kind at the default rate (``synthesize`` then places each kind
    once when there are enough episodes). A rate is a share of episodes in (0, 1]; a
    faulty episode has one fault, so the rates may add up to at most 1.
    """
    text = (spec or "").strip()
    if text in ("", "none"):
        return {}
    if text == "all":
        return {kind: DEFAULT_RATE for kind in FAULT_KINDS}
    if text == "realistic":
        return dict(REALISTIC)
    rates: dict[str, float] = {}
    for part in text.split(","):
        part = part.strip()
        kind, sep, value = part.partition("=")
        kind = kind.strip()
        if kind in ("all", "none", "realistic"):
            raise UsageError(
                f"fault spec {spec!r}: '{kind}' cannot be combined with other kinds",
                hint="use it alone, or list the kinds",
            )
        if kind not in FAULT_KINDS:
            raise UsageError(f"unknown fault kind {kind!r} in {spec!r}", hint="known kinds: " + ", ".join(FAULT_KINDS))
        if kind in rates:
            raise UsageError(f"fault kind {kind!r} given twice in {spec!r}")
        rate = DEFAULT_RATE
        if sep:
            try:
                rate = float(value)
            except ValueError:
                rate = math.nan
            if not 0.0 < rate <= 1.0:
                raise UsageError(
                    f"fault rate for {kind!r} must be a number in (0, 1], got {value.strip()!r}", hint="e.g. nan=0.05"
                )
        rates[kind] = rate
    total = sum(rates.values())
    if total > 1.0 + 1e-9:
        raise UsageError(
            f"fault rates in {spec!r} add up to {total:g}; at most 1",
            hint="an episode carries one fault, so the rates share the episodes",
        )
    return rates


def assign(spec: str, rates: dict[str, float], episodes: int, seed: int) -> list[str | None]:
    """The fault kind of every episode (None = clean), fixed by the seed alone."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_FAULT_KEY,)))
    kinds: list[str | None] = [None] * episodes
    if (spec or "").strip() == "all" and episodes >= len(FAULT_KINDS):
        for index, kind in zip(
            rng.choice(episodes, len(FAULT_KINDS), replace=False).tolist(), rng.permutation(list(FAULT_KINDS)).tolist()
        ):
            kinds[index] = kind
        return kinds
    names = list(rates)
    edges = np.cumsum([rates[k] for k in names])
    for index, u in enumerate(rng.random(episodes).tolist()):
        slot = int(np.searchsorted(edges, u, side="right"))
        if slot < len(names):
            kinds[index] = names[slot]
    return kinds


class Injection:
    """One fault in one episode: how it changes generation, the arrays, and the file."""

    def __init__(self, kind: str):
        if kind not in FAULT_KINDS:
            raise ValueError(kind)
        self.kind = kind
        self.code, self.key = _KINDS[kind]
        self.frames: list[int] | None = None
        self._chosen: list[int] = []

    def options(self) -> dict:
        """Keyword arguments for ``episode.generate``."""
        if self.kind == "gap":
            return {"min_duration": GAP_MIN_FRAMES / 10.0 + 0.05}
        if self.kind == "idle_pause":
            return {"idle_pause": True}
        if self.kind == "control_rate":
            return {"hz": FAST_HZ}
        if self.kind in ("frame_drop", "not_increasing"):
            return {"tick_hook": self._tick_hook}
        return {}

    def _tick_hook(self, rng: np.random.Generator, jitter: np.ndarray) -> None:
        n = len(jitter)
        if self.kind == "not_increasing":
            chosen = [int(rng.integers(n // 4, 3 * n // 4))]
        else:
            # Single drops at least 3 apart, so no kept frame neighbours two removed ones.
            chosen = []
            for k in rng.permutation(np.arange(2, n - 2)).tolist():
                if len(chosen) >= round(FRAME_DROP_SHARE * n):
                    break
                if all(abs(k - c) >= 3 for c in chosen):
                    chosen.append(k)
            chosen.sort()
        low, high = _NEIGHBOUR_JITTER
        for k in chosen:
            jitter[k - 1] = rng.uniform(low, high)
            jitter[k + 1] = -rng.uniform(low, high)
        self._chosen = chosen

    def apply(self, ep: Episode, rng: np.random.Generator) -> None:
        getattr(self, f"_{self.kind}")(ep, rng)

    def after_write(self, path: Path) -> None:
        if self.kind == "corrupt":
            os.truncate(path, path.stat().st_size // 2)

    def record(self, episode_id: str) -> dict:
        return {
            "episode": episode_id,
            "kind": self.kind,
            "code": self.code,
            "key": self.key,
            "frames": self.frames,
            "tolerance": TOLERANCE.get(self.kind, 0),
        }

    # One method per kind; each leaves every other rule satisfied.

    def _corrupt(self, ep, rng):
        pass  # the written file is cut short: see after_write

    def _control_rate(self, ep, rng):
        pass  # the episode is generated at FAST_HZ: see options

    def _empty(self, ep, rng):
        ep.keep_frames(np.zeros(ep.frames, dtype=bool))
        ep.raw = {name: (data[:0], stamps[:0]) for name, (data, stamps) in ep.raw.items()}

    def _external_link(self, ep, rng):
        import h5py

        # Deliberately dangling: the target lies outside the dataset folder.
        ep.observations["joint_positions"] = h5py.ExternalLink("../outside.h5", "/data")

    def _unequal_length(self, ep, rng):
        ep.actions["gripper"] = ep.actions["gripper"][:-1]

    def _missing_key(self, ep, rng):
        del ep.actions["gripper"]

    def _wrong_shape(self, ep, rng):
        ep.observations["joint_positions"] = ep.observations["joint_positions"][:, :6].copy()

    def _wrong_dtype(self, ep, rng):
        ep.observations["joint_positions"] = ep.observations["joint_positions"].astype(np.float64)

    def _unexpected_key(self, ep, rng):
        # An accelerometer someone forgot to declare: gravity plus a little vibration.
        data = np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, 0.05, (ep.frames, 3))
        ep.observations["extra_sensor"] = data.astype(np.float32)

    def _span(self, rng, frames: int, shortest: int, longest: int) -> tuple[int, int]:
        length = int(rng.integers(shortest, longest + 1))
        a = int(rng.integers(5, frames - length - 5))
        self.frames = [a, a + length - 1]
        return a, a + length

    def _nan(self, ep, rng):
        a, b = self._span(rng, ep.frames, 1, 4)
        dims = rng.choice(6, int(rng.integers(1, 7)), replace=False)
        delta = ep.actions["delta_ee"]
        for d in dims.tolist():
            delta[a:b, d] = np.nan

    def _out_of_range(self, ep, rng):
        a, b = self._span(rng, ep.frames, 2, 6)
        ep.observations["joint_positions"][a:b, 2] = 3.5

    def _saturation(self, ep, rng):
        # Gain set per dimension so that well over half of every dimension's samples clip:
        # far past the 5% limit however the check counts (per key or per dimension).
        delta = ep.actions["delta_ee"].astype(np.float64)
        gain = 1.0 / np.maximum(np.quantile(np.abs(delta), 0.35, axis=0), 1e-6)
        ep.actions["delta_ee"] = np.clip(delta * gain, -1.0, 1.0).astype(np.float32)

    def _quaternion_scale(self, ep, rng):
        a, b = self._span(rng, ep.frames, 3, 10)
        ep.observations["ee_pose"][a:b, 3:7] *= np.float32(1.03)

    def _quaternion_invalid(self, ep, rng):
        a, b = self._span(rng, ep.frames, 1, 5)
        ep.observations["ee_pose"][a:b, 3:7] *= np.float32(1.5)

    def _not_increasing(self, ep, rng):
        # A repeated tick: the clock stalls for one frame. (Stepping it back 10 ms instead
        # would stretch the next interval to 2.1 periods, which is also a T102 gap.)
        (k,) = self._chosen
        ep.timestamps[k] = ep.timestamps[k - 1]
        for stamps in ep.observation_timestamps.values():
            stamps[k] = stamps[k - 1] + 0.0005  # cameras stamp by the same clock
        self.frames = [k, k]

    def _gap(self, ep, rng):
        i = int(rng.integers(ep.frames // 4, 3 * ep.frames // 4))
        keep = np.ones(ep.frames, dtype=bool)
        keep[i : i + 2] = False
        ep.keep_frames(keep)
        self.frames = [i - 1, i]

    def _frame_drop(self, ep, rng):
        keep = np.ones(ep.frames, dtype=bool)
        keep[self._chosen] = False
        ep.keep_frames(keep)

    def _duration(self, ep, rng):
        keep = np.arange(ep.frames) < DURATION_FRAMES
        ep.keep_frames(keep)
        data, stamps = ep.raw["wrist_force"]
        inside = stamps <= ep.timestamps[-1] + 0.05
        ep.raw["wrist_force"] = (data[inside], stamps[inside])

    def _capture_skew(self, ep, rng):
        a, b = self._span(rng, ep.frames, 3, 10)
        ep.observation_timestamps["image_wrist"][a:b] += 0.040

    def _raw_gap(self, ep, rng):
        data, stamps = ep.raw["wrist_force"]
        j = int(rng.integers(len(stamps) // 4, 3 * len(stamps) // 4))
        keep = np.ones(len(stamps), dtype=bool)
        keep[j : j + RAW_GAP_SAMPLES] = False
        ep.raw["wrist_force"] = (data[keep], stamps[keep])
        self.frames = [j - 1, j]

    def _idle_pause(self, ep, rng):
        a, b = ep.plan.pause_frames
        self.frames = [a, b]

    def _jerk(self, ep, rng):
        speed = np.linalg.norm(np.gradient(ep.truth_position, ep.timestamps, axis=0), axis=1)
        moving = np.flatnonzero(speed > 0.05)
        moving = moving[(moving >= 5) & (moving < ep.frames - 5)]
        k = int(rng.choice(moving))
        ep.observations["ee_pose"][k, 0] += np.float32(0.03 * rng.choice([-1.0, 1.0]))
        self.frames = [k, k]

    def _metadata_invalid(self, ep, rng):
        ep.metadata = "{not json"

    def _metadata_missing(self, ep, rng):
        del ep.metadata["operator_id"]

    def _metadata_not_allowed(self, ep, rng):
        ep.metadata["task_variant"] = "pick_banana"
        ep.metadata["language"] = "pick up the banana and put it on the mat"
