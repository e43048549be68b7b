"""Exporters, registered by name: each writes one training format from a version folder.

An exporter is a ``write(job, out, episodes)`` function that writes the given episodes (in
export order: train, then val, then test) into the folder ``out`` and returns each episode's
place in the export (``{id: {"index": i, ...}}``) for ``episode_map.json``; and an optional
``verify(out, source)`` that loads the export with the format's real consumer and compares
every value (raising ``Mismatch``), with the pip extra that provides that consumer.
The pipeline (``democli.pipeline.export``) does the rest: the clock check, statistics,
splits, the card, the atomic rename.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from democli.exporters.vectors import Layout

CODECS = {"libsvtav1": "av1", "h264": "h264"}  # encoder -> the codec name info.json records


class Mismatch(AssertionError):
    """The consumer's view of an export differs from the source: names key, episode and frame."""

    def __init__(self, key: str, episode: str, frame: int | None, detail: str = ""):
        where = f"{key}, episode {episode}" + (f", frame {frame}" if frame is not None else "")
        super().__init__(f"mismatch at {where}" + (f": {detail}" if detail else ""))
        self.key, self.episode, self.frame = key, episode, frame


class ConsumerMissing(ImportError):
    """The real consumer of a format is not importable here; names the extra that gives it."""


@contextmanager
def consumer(name: str, install: str):
    """Import a format's real consumer inside this block; if it is missing, say how to get it."""
    try:
        yield
    except ImportError as exc:
        raise ConsumerMissing(f"{name} is not importable ({exc}); install it with {install}") from None


@dataclass(frozen=True)
class EpisodeInfo:
    """What the map learned about one episode (small, plain): used by writers and the card."""

    id: str
    split: str
    frames: int
    task: str
    start_time: float | None
    metadata: dict[str, Any]
    stats: dict[str, dict[str, Any]]  # per-episode statistics by export feature name
    steps: tuple[str, ...] = ()  # the per-step signals the source holds (reward, done, success)


@dataclass
class Job:
    """Everything an exporter needs; episodes are opened one at a time through ``open``."""

    root: Path
    contract: Any
    layout: Layout
    name: str
    episodes: list[EpisodeInfo]  # export order
    refs: dict[str, Any]  # id -> EpisodeRef
    stats: dict[str, dict[str, Any]]  # train statistics by export feature name (lists)
    video: bool = False
    codec: str = "libsvtav1"
    chunk: int = 16
    history: int = 2
    extra: dict[str, Any] = field(default_factory=dict)
    stride: int = 1  # export --fps: every stride-th frame
    resize: dict[str, Any] = field(default_factory=dict)  # export --image-size: dataset path -> resize.Placement
    # The driver's ordered map over the workers (fn, context, items) -> results in item order, set by
    # the pipeline; None: ``encoded`` encodes here, one episode after another. Never sent to a worker.
    mapper: Callable[..., Iterator[dict[str, Any]]] | None = field(default=None, repr=False, compare=False)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["mapper"] = None
        return state

    @property
    def codec_name(self) -> str:
        return CODECS[self.codec]

    def encoded(self, format: str, tasks: list[Any]) -> Iterator[dict[str, Any]]:
        """The format's per-episode encoding (``stages.export.encode_episode``) of each
        ``EncodeTask``, yielded in the order of ``tasks`` whichever worker finished first."""
        from democli.errors import InputError
        from democli.stages.export import EncodeContext, encode_episode

        ctx = EncodeContext(str(self.root), self, format)
        items = [(self.refs[t.info.id], t) for t in tasks]
        results = (
            self.mapper(encode_episode, ctx, items)
            if self.mapper is not None
            else (encode_episode(ctx, item) for item in items)
        )
        for task, result in zip(tasks, results):
            if result.get("error"):
                raise InputError(
                    f"episode {task.info.id} cannot be exported: {result['error']}",
                    hint="validate and clean the version first; export needs every episode readable",
                )
            yield result

    def open(self, episode_id: str):
        from democli.formats import open_episode

        return view(open_episode(self.root, self.refs[episode_id], self.contract), self.stride, self.resize)


def view(episode, stride: int = 1, resize: dict[str, Any] | None = None):
    """An opened episode as the export sees it: every ``stride``-th frame (--fps), cameras resized
    (--image-size). Every exporter and the export's statistics read through this one view."""
    from democli.exporters.resize import Resized
    from democli.exporters.vectors import Downsampled

    if stride > 1:
        episode = Downsampled(episode, stride)
    return Resized(episode, resize) if resize else episode


@dataclass(frozen=True)
class Exporter:
    name: str
    write: Callable[[Job, Path, list[EpisodeInfo]], dict[str, dict[str, Any]]]
    description: str
    consumer: str  # what loads it, for the card and --verify
    verify: Callable[[Path, Path], dict] | None = None
    extra: str | None = None  # the pip extra that installs the consumer
    consumer_verified: bool = True  # False: layout-checked only (the consumer is not on a registry)
    video: bool = False  # supports --video
    split_folders: bool = False  # always one folder per split (--split-layout has nothing to change)
    requires: tuple[str, ...] = ()  # modules --verify imports: checked before anything is written
    distribution: str | None = None  # the installed package whose version a verification names
    checks: tuple[str, ...] = ()  # what --verify compares, for reports/export.json "verified"
    drops: Callable[[Job], list[dict]] | None = None  # what this format cannot hold: [{field, reason}]
    # (job, stages.export.EncodeTask, opened episode) -> what ``write`` needs of that episode, encoded:
    # run in the workers (``Job.encoded``) so the writer only writes finished bytes in episode order.
    encode: Callable[[Job, Any, Any], dict[str, Any]] | None = None

    @property
    def install(self) -> str:
        return f"pip install 'democli[{self.extra}]'" if self.extra else ""

    def missing(self) -> str | None:
        """The first module --verify needs that is not importable here, else None."""
        import importlib.util

        for module in self.requires:
            try:
                if importlib.util.find_spec(module) is None:
                    return module
            except (ImportError, ValueError):
                return module
        return None

    def consumer_version(self) -> str | None:
        from importlib import metadata

        if not self.distribution:
            return None
        try:
            return metadata.version(self.distribution)
        except metadata.PackageNotFoundError:
            return None


EXPORTERS: dict[str, Exporter] = {}


def register(exporter: Exporter) -> Exporter:
    if exporter.name in EXPORTERS:
        raise ValueError(f"exporter {exporter.name!r} registered twice")
    EXPORTERS[exporter.name] = exporter
    return exporter


def _register_builtin() -> None:
    from democli.exporters import act, diffusion_policy, lerobot, rlds, robomimic

    for module in (lerobot, rlds, robomimic, act, diffusion_policy):
        register(module.EXPORTER)


def get(name: str) -> Exporter:
    if not EXPORTERS:
        _register_builtin()
    return EXPORTERS[name]


def canonical(name: str) -> str:
    """A format as ``--to`` may spell it: ``diffusion_policy`` is ``diffusion-policy`` (the name
    every export records); an unknown name is returned as given."""
    spelled = name.replace("_", "-")
    return spelled if spelled in names() else name


def names() -> tuple[str, ...]:
    if not EXPORTERS:
        _register_builtin()
    return tuple(EXPORTERS)


def success_of(root: Path, episode_id: str, metadata: dict[str, Any]) -> bool | None:
    """Three-valued success (DESIGN §5): an annotation's or the metadata's bool, else None (unknown).

    Never a guess: a missing label, ``null`` or anything not a bool is unknown."""
    from democli.annotations.sidecar import export_fields

    fields = export_fields(root, episode_id, metadata)
    value = metadata.get("success") if fields is None else fields["success"]
    return value if isinstance(value, bool) else None


STEP_DTYPES = {"reward": "float32", "done": "bool", "success": "bool"}  # a per-step signal's export dtype


def held_steps(episodes: list[EpisodeInfo]) -> list[str]:
    """The per-step signals every exported episode has (a column or array that spans them all)."""
    if not episodes:
        return []
    return sorted(set.intersection(*(set(e.steps) for e in episodes)) & set(STEP_DTYPES))


def step_drops(job: Job, held: tuple[str, ...], where: str) -> list[dict[str, str]]:
    """The source's per-step signals (``steps/<signal>``) this export does not hold, named; ``held``
    is what the format writes from the source (``where`` says where)."""
    have = sorted({s for e in job.episodes for s in e.steps})
    out = []
    for signal in have:
        if signal not in held:
            out.append({"field": f"steps/{signal}", "reason": f"the source's per-step {signal}: {where}"})
    return out


def declares_names(job: Job) -> bool:
    """Whether any exported vector key has dimension names of its own (not just key and index)."""
    return any(job.contract.keys[p.path].names for p in (*job.layout.state, *job.layout.action))


def not_carried(entries) -> list[dict[str, str]]:
    """``[{field, reason}]`` sorted and without repeats: the one shape reports/export.json and the card use."""
    seen = {(str(e["field"]), str(e["reason"])) for e in entries}
    return [{"field": f, "reason": r} for f, r in sorted(seen)]


QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


def exact_stats(x: np.ndarray) -> dict[str, list]:
    """LeRobot's statistics of a (N, D) array, computed exactly (population std, true quantiles)."""
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    out = {
        "count": [int(len(x))],
        "min": x.min(axis=0).tolist(),
        "max": x.max(axis=0).tolist(),
        "mean": x.mean(axis=0).tolist(),
        "std": x.std(axis=0).tolist(),
    }
    for name, q in QUANTILES.items():
        out[name] = np.quantile(x, q, axis=0).tolist()
    return out


def _uint8_stats(flat: np.ndarray) -> dict[str, list]:
    """``exact_stats(flat / 255.0)`` of uint8 (N, C) values from one 256-bin count per channel:
    the same min, max and linearly interpolated quantiles (numpy's default method, on the
    sorted values the counts stand for), mean and population std from the counts — without
    converting or sorting millions of pixels (8 full-size frames are 7 M values)."""
    n, c = flat.shape
    levels = np.arange(256, dtype=np.float64) / 255.0
    planes = np.ascontiguousarray(flat.T)  # one channel's values contiguous for bincount
    counts = np.stack([np.bincount(planes[k], minlength=256) for k in range(c)]).astype(np.float64)
    ends = np.cumsum(counts, axis=1)  # ends[k, v]: how many values of channel k are <= v
    mean = counts @ levels / n
    var = np.array([counts[k] @ (levels - mean[k]) ** 2 for k in range(c)]) / n
    out: dict[str, list] = {
        "count": [int(n)],
        "min": [float(levels[np.flatnonzero(counts[k])[0]]) for k in range(c)],
        "max": [float(levels[np.flatnonzero(counts[k])[-1]]) for k in range(c)],
        "mean": mean.tolist(),
        "std": np.sqrt(var).tolist(),
    }

    def value(k: int, i: np.ndarray) -> np.ndarray:  # the i-th smallest value of channel k
        return levels[np.searchsorted(ends[k], i, side="right")]

    for name, q in QUANTILES.items():
        h = (n - 1) * q
        lo = np.floor(h)
        row = []
        for k in range(c):
            a, b = value(k, np.array([lo, min(lo + 1, n - 1)]))
            row.append(float(a + (h - lo) * (b - a)))
        out[name] = row
    return out


def image_stats(frames: np.ndarray) -> dict[str, list]:
    """Per-channel statistics of uint8 (N, H, W, C) frames scaled to [0, 1], shaped (C, 1, 1)."""
    x = np.asarray(frames)
    c = x.shape[-1]
    flat = x.reshape(-1, c)
    out = _uint8_stats(flat) if flat.dtype == np.uint8 and len(flat) else exact_stats(flat.astype(np.float64) / 255.0)
    shaped: dict[str, list] = {"count": [int(x.shape[0])]}
    for k, v in out.items():
        if k != "count":
            shaped[k] = [[[float(e)]] for e in v]
    return shaped
