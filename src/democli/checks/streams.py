"""V202: a camera stream that never changes across the dataset."""

from __future__ import annotations

import hashlib

from democli.checks.base import Finding, dataset_rule
from democli.checks.view import EpisodeView


def _digests(view: EpisodeView, path: str) -> list[str] | None:
    import numpy as np

    cheap = getattr(view.episode, "frame_digests", None)
    found = cheap(path) if cheap is not None else None
    if found is not None or not view.deep:
        return found
    if view.episode.arrays[path].compression == "video":  # the camera checks' one decoding pass
        from democli.checks.cameras import scan

        return scan(view, path).digests
    out = []
    for batch in view.episode.iter_frames(path):
        for frame in np.asarray(batch):
            out.append(hashlib.blake2b(np.ascontiguousarray(frame).tobytes(), digest_size=8).hexdigest())
    return out


def _merge(merged, partial):
    """Per key: the one digest every frame so far shares (None once two differ) and the frame count."""
    merged = {} if merged is None else merged
    for path, (digest, n) in partial.items():
        if path in merged:
            have, frames = merged[path]
            merged[path] = (digest if digest == have else None, frames + n)
        else:
            merged[path] = (digest, n)
    return merged


def _finish(merged, contract, severity: str):
    for path, (digest, frames) in sorted((merged or {}).items()):
        if digest is not None and frames > 1:
            yield Finding(
                "V202",
                severity,
                None,
                path,
                None,
                f"{path} shows the same frame in every frame of every episode ({frames} frames): "
                "a placeholder or disconnected camera",
            )


@dataset_rule("V202", "values.constant_stream", "warning", merge=_merge, finish=_finish)
def constant_stream(view: EpisodeView):
    """A camera stream holds one identical frame throughout the whole dataset.

    A placeholder camera slot (RLDS datasets pad missing cameras with a constant image) or a
    camera that delivered one frame and froze looks healthy in each episode; a policy given it
    as input learns nothing from it and wastes capacity. Frames are compared by the digest of
    their stored bytes when the reader has them cheaply (encoded RLDS images); otherwise only
    with ``--deep`` (a video's frames by the digest of their decoded luminance, every 4th pixel and row).
    """
    partial = {}
    for group in ("observations",):
        for path in view.episode.paths(group):
            if not view.is_image(path) or path in view.episode.blocked:
                continue
            if path in view.read_errors:
                continue
            try:
                digests = _digests(view, path)
            except MemoryError:
                raise
            except Exception as exc:  # a corrupt chunk is F105's finding, not a crash of this rule
                view.read_errors[path] = f"{type(exc).__name__}: {exc}"
                continue
            if not digests:
                continue
            partial[path] = (digests[0] if len(set(digests)) == 1 else None, len(digests))
    return partial
