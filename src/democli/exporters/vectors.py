"""The contract's ``export:`` block turned into the vectors training code reads (DESIGN §4).

``state`` keys are concatenated in order into one state vector and ``action`` keys into one
action vector, each dimension named from its key and the contract's ``names`` (else its
index); image keys travel per camera. A contract without an ``export:`` block exports every
non-image observation as state and every action as action, in name order, and every image
key under its camera (else its key name).

The export's clock is ``control_hz``: frame ``i`` is at ``i / control_hz``. An episode whose
measured timestamps stray from that grid by more than a quarter period, or that has a gap
over ``timestamps.max_gap_periods``, is refused (resampling is ``clean``'s job); the measured
times, relative to the first frame, travel as an extra feature.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from democli.contract import Contract, KeySpec

VECTOR_DTYPE = np.float32  # every consumer trains on float32; float64 sources are narrowed (stated in the card)


@dataclass(frozen=True)
class Part:
    """One contract key's slice of an exported vector."""

    path: str  # dataset path, e.g. observations/joint_positions
    start: int
    stop: int
    names: tuple[str, ...]
    units: str | None = None
    frame: str | None = None
    dtype: str = "float32"


@dataclass(frozen=True)
class Layout:
    hz: float
    state: tuple[Part, ...]
    action: tuple[Part, ...]
    images: tuple[tuple[str, str], ...]  # (dataset path, camera name), contract order
    image_shapes: dict[str, tuple[int, ...]] = field(default_factory=dict)  # by camera
    language: str | None = None  # metadata field, or a fixed task text
    max_gap_periods: float = 2.0

    @property
    def state_names(self) -> list[str]:
        return [n for p in self.state for n in p.names]

    @property
    def action_names(self) -> list[str]:
        return [n for p in self.action for n in p.names]

    @property
    def state_dim(self) -> int:
        return self.state[-1].stop if self.state else 0

    @property
    def action_dim(self) -> int:
        return self.action[-1].stop if self.action else 0

    @property
    def cameras(self) -> list[str]:
        return [cam for _path, cam in self.images]


def _parts(specs: list[KeySpec]) -> tuple[Part, ...]:
    """Dimension names as the contract (and so the source) has them; ``<key>.<i>`` for a key
    without ``names:``, and ``<key>.<name>`` only where two keys of one vector share a name."""
    given = [n for spec in specs for n in (spec.names or ())]
    clash = {n for n in given if given.count(n) > 1}
    out, start = [], 0
    for spec in specs:
        n = int(np.prod(spec.shape)) if spec.shape else 1
        if spec.names:
            names = tuple(f"{spec.name}.{x}" if x in clash else str(x) for x in spec.names)
        else:
            names = tuple(f"{spec.name}.{x}" for x in range(n))
        out.append(Part(spec.path, start, start + n, names, spec.units, spec.frame, spec.dtype))
        start += n
    return tuple(out)


def layout_of(contract: Contract) -> Layout:
    e = contract.export or {}
    obs, act = contract.observations, contract.actions
    if e.get("state") or e.get("action") or e.get("images"):
        state = [obs[k] for k in e.get("state") or ()]
        action = [act[k] for k in e.get("action") or ()]
        images = [(obs[k].path, str(cam)) for k, cam in (e.get("images") or {}).items()]
    else:
        state = [s for _k, s in sorted(obs.items()) if not s.is_image]
        action = [s for _k, s in sorted(act.items())]
        images = [(s.path, s.camera or s.name) for _k, s in sorted(obs.items()) if s.is_image]
    shapes = {cam: tuple(contract.keys[path].shape) for path, cam in images}
    return Layout(
        float(contract.control_hz),
        _parts(state),
        _parts(action),
        tuple(images),
        shapes,
        contract.metadata_language,
        float(contract.max_gap_periods),
    )


def metadata_of(episode) -> dict[str, Any]:
    if not episode.metadata_raw:
        return {}
    try:
        value = json.loads(episode.metadata_raw)
    except (ValueError, RecursionError):
        return {}
    return value if isinstance(value, dict) else {}


def task_text(metadata: dict[str, Any], layout: Layout) -> str:
    """The contract's ``metadata.language``: a metadata field's value, else the text itself."""
    lang = layout.language
    if lang is None:
        return str(metadata.get("language") or metadata.get("task_id") or "")
    if lang in metadata and metadata[lang] is not None:
        return str(metadata[lang])
    return lang


def concat(episode, parts: tuple[Part, ...], frames: int) -> np.ndarray:
    cols = [np.asarray(episode.read(p.path)).reshape(frames, -1).astype(VECTOR_DTYPE, copy=False) for p in parts]
    if not cols:
        return np.zeros((frames, 0), dtype=VECTOR_DTYPE)
    return np.ascontiguousarray(np.concatenate(cols, axis=1))


@dataclass
class Frames:
    """One episode in export form; images are read on demand (they dominate memory)."""

    id: str
    state: np.ndarray  # (T, S) float32
    action: np.ndarray  # (T, A) float32
    measured: np.ndarray  # (T,) float64 seconds since the first frame
    start_time: float | None  # the first timestamp (seconds since the epoch when recorded so)
    metadata: dict[str, Any]
    task: str
    steps: dict[str, np.ndarray] = field(default_factory=dict)  # the source's per-step signals

    @property
    def frames(self) -> int:
        return len(self.state)


def step_signals(episode, frames: int) -> dict[str, np.ndarray]:
    """The source's per-step signals (``steps/reward``, ``steps/done``, ``steps/success``) by
    signal name, where the episode has one value per frame, every one finite: an export writes
    these instead of making them up from the success label (an RLDS export's NaN reward says
    "unknown", which the label already carries)."""
    from democli.formats.episode import STEPS

    out = {}
    for path in episode.paths(STEPS) if hasattr(episode, "paths") else ():
        info = episode.arrays[path]
        if info.shape not in ((frames,), (frames, 1)) or info.dtype not in _SIGNAL_DTYPES:
            continue
        value = np.asarray(episode.read(path)).reshape(frames)
        if np.isfinite(value.astype(np.float64)).all():
            out[path.split("/", 1)[1]] = value
    return out


_SIGNAL_DTYPES = ("bool", "uint8", "int8", "int16", "int32", "int64", "float16", "float32", "float64")


def read_frames(episode, layout: Layout) -> Frames:
    ts = np.asarray(episode.read("timestamps"), dtype=np.float64)
    frames = len(ts)
    meta = metadata_of(episode)
    return Frames(
        episode.id,
        concat(episode, layout.state, frames),
        concat(episode, layout.action, frames),
        ts - ts[0] if frames else ts,
        float(ts[0]) if frames else None,
        meta,
        task_text(meta, layout),
        step_signals(episode, frames),
    )


def clock_problem(timestamps: np.ndarray, hz: float, max_gap_periods: float) -> dict | None:
    """A T finding when the episode is not on the ``control_hz`` grid; None when it is: the one
    clock policy of ``checks.timing.clock_verdict``, which validate's T rules and clean's
    repairs share, so what clean repairs export accepts."""
    from democli.checks.timing import clock_verdict

    return clock_verdict(timestamps, hz, max_gap_periods)


# --- export --fps: every k-th frame of the control stream --------------------------------------

STRIDED_GROUPS = ("observations/", "actions/", "observation_timestamps/", "steps/")


def downsample_factor(control_hz: float, fps: float | None) -> int:
    """The integer k with ``fps * k == control_hz`` (export --fps); 1 without fps. ValueError
    (message for the user) when fps is not control_hz divided by a whole number."""
    if fps is None:
        return 1
    if not fps > 0:
        raise ValueError(f"--fps must be above 0, got {fps:g}")
    k = control_hz / fps
    if abs(k - round(k)) > 1e-9 or round(k) < 1:
        rates = [control_hz / d for d in range(1, 13) if control_hz / d >= 1]
        whole = [x for x in rates if x == int(x)] or rates
        raise ValueError(
            f"--fps {fps:g} does not divide the control rate {control_hz:g} Hz by a whole number; "
            f"choose one of {', '.join(f'{x:g}' for x in whole)}"
        )
    return int(round(k))


def strided(path: str) -> bool:
    """Whether a dataset path is on the control clock (one row per frame), so --fps strides it."""
    return path == "timestamps" or path.startswith(STRIDED_GROUPS) or path == "actions"


class Downsampled:
    """An opened episode seen at every ``k``-th frame (frames 0, k, 2k, ...) of its control-rate
    arrays: timestamps, observations (cameras too), capture timestamps and actions; raw streams and
    metadata as they are. Every exporter and the export's statistics read through it, so what is
    exported, and only that, is what the statistics describe."""

    def __init__(self, episode, k: int):
        from dataclasses import replace

        self._episode, self._k = episode, k
        self.arrays = {
            p: (replace(a, shape=(-(-a.shape[0] // k),) + tuple(a.shape[1:])) if strided(p) and a.shape else a)
            for p, a in episode.arrays.items()
        }

    def __getattr__(self, name: str):
        return getattr(self._episode, name)

    def read(self, path: str) -> np.ndarray:
        value = self._episode.read(path)
        return value[:: self._k] if strided(path) else value

    def read_slice(self, path: str, start: int, stop: int) -> np.ndarray:
        if not strided(path):
            return self._episode.read_slice(path, start, stop)
        rows = [self._episode.read_slice(path, i * self._k, i * self._k + 1) for i in range(start, stop)]
        return np.concatenate(rows) if rows else self._episode.read_slice(path, 0, 0)

    def iter_frames(self, path: str, batch: int = 16):
        n = self.arrays[path].frames
        for start in range(0, n, batch):
            yield self.read_slice(path, start, min(n, start + batch))

    def __enter__(self) -> "Downsampled":
        self._episode.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._episode.__exit__(*exc)
