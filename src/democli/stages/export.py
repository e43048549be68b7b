"""export's per-episode work, run in the workers: one episode opened once through the export's view
(``--fps``, ``--image-size``), its frames encoded as the format stores them (a LeRobot episode's PNG
images and parquet table, an RLDS episode's TFRecord record, an ACT episode's HDF5 file) and its
per-episode image statistics taken in the same pass, from the frames it encodes.

The driver (``democli.pipeline.export`` through the format's writer) sends one ``EncodeTask`` per
episode through the shared runner's ordered map and writes what comes back in episode order, so
the bytes written do not depend on how many workers encoded them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

IMAGE_STAT_FRAMES = 8  # per-episode image statistics, as normalize samples them


@dataclass(frozen=True)
class EncodeContext:
    """What every worker gets once: the input's root (the runner checks links against it), the
    export's job (without its driver-side mapper) and the format whose encoder runs."""

    root: str
    job: Any  # democli.exporters.Job
    format: str


@dataclass(frozen=True)
class EncodeTask:
    """One episode to encode: its export index, what the map learned of it, and the writer's
    per-episode settings (first row, task index, file to write, ...)."""

    index: int
    info: Any  # democli.exporters.EpisodeInfo
    args: dict[str, Any] = field(default_factory=dict)


def encode_episode(ctx: EncodeContext, item: tuple[Any, EncodeTask]) -> dict[str, Any]:
    """One episode encoded by the format's encoder (runs in a worker); item is (EpisodeRef, task)."""
    from democli.exporters import get

    ref, task = item
    encoder = get(ctx.format).encode
    if encoder is None:
        raise ValueError(f"the {ctx.format} export has no per-episode encoder")
    with ctx.job.open(task.info.id) as episode:
        result = encoder(ctx.job, task, episode)
    result["id"] = ref.id
    return result


def stat_picks(frames: int) -> np.ndarray:
    """The frames the per-episode image statistics sample: IMAGE_STAT_FRAMES evenly spaced."""
    return np.unique(np.linspace(0, frames - 1, IMAGE_STAT_FRAMES).round().astype(int))


def camera_stats(job: Any, episode: Any, path: str, frames: int, decoded: np.ndarray | None = None) -> dict[str, Any]:
    """One camera's per-episode statistics (``exporters.image_stats``) over the sampled frames:
    taken from ``decoded``, the exported frames the encoder already holds, where they are the
    source's frames (no ``--image-size`` on this camera); else read from the source as stored."""
    from democli.exporters import image_stats

    picks = stat_picks(frames)
    if decoded is not None and path not in job.resize:
        return image_stats(decoded[picks])
    # Downsampled row i is row i*stride; the statistics describe the source's frames, not resized ones.
    return image_stats(episode.read_frames(path, picks * job.stride))
