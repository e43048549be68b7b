"""The contract's ``source:`` mappings and the derived clock, applied once in the reader layer.

A contract key may say where it lives in a foreign layout: ``source: obs/eef_pos``,
``source: actions[0:6]``, ``source: observation.state[0:7]``, ``source: video:observation.images.top``
(a camera whose frames are a LeRobot video, decoded on read). Readers name every array they
present by its native name (``Episode.native``); ``bind`` presents the contract key under its
canonical path, sliced along the last axis when asked, and hides the native array it came
from, so every rule sees the contract's keys and nothing else changes. Layouts without a
clock (robomimic, grouped files without timestamps) get timestamps at the contract's control
rate; the reader records that in its facts and one info finding says so (F210).
"""

from __future__ import annotations

import re

import numpy as np

from democli.formats.episode import ArrayInfo, Episode

SOURCE_RE = re.compile(r"^(?P<name>[^\[\]]+?)(\[(?P<a>\d*):(?P<b>\d*)\])?$")


VIDEO_PREFIX = "video:"  # ``source: video:observation.images.top``: a camera stored as a LeRobot video


def parse_source(text: str) -> tuple[str, int | None, int | None]:
    text = text.strip()
    if text.startswith(VIDEO_PREFIX):  # the camera reads like any other key; the prefix documents where
        text = text[len(VIDEO_PREFIX) :].strip()
    m = SOURCE_RE.match(text)
    if not m:
        raise ValueError(f"source {text!r} is not NAME or NAME[a:b]")
    a = int(m.group("a")) if m.group("a") else None
    b = int(m.group("b")) if m.group("b") else None
    return m.group("name"), a, b


def resolve(episode: Episode, name: str) -> str | None:
    """The presented dataset path of a native (or already canonical) array name."""
    native = getattr(episode, "native", {}) or {}
    if name in native:
        return native[name]
    stripped = name.lstrip("/")
    if stripped in native:
        return native[stripped]
    if stripped in (getattr(episode, "hidden", {}) or {}):
        return stripped
    if stripped in episode.arrays or stripped in episode.blocked:
        return stripped
    return None


class BoundEpisode(Episode):
    """An episode seen through a contract: sources mapped, a clock derived when there is none."""

    def __init__(self, inner: Episode, contract):
        super().__init__(inner.ref)
        self.inner = inner
        self.arrays = dict(inner.arrays)
        self.blocked = dict(inner.blocked)
        self.metadata_raw = inner.metadata_raw
        self.metadata_error = inner.metadata_error
        self.stored_bytes = inner.stored_bytes
        self.blocked_whole = inner.blocked_whole
        self.native = dict(getattr(inner, "native", {}) or {})
        self._views: dict[str, tuple[str, int | None, int | None]] = {}
        self._period: float | None = None
        consumed: set[str] = set()
        for path, spec in sorted(contract.keys.items()):
            if not spec.source:
                continue
            name, a, b = parse_source(spec.source)
            src = resolve(inner, name)
            if src is None:
                continue  # S101 reports the key as missing
            consumed.add(src)
            if src in inner.blocked:
                self.blocked[path] = inner.blocked[src]
                continue
            info = inner.arrays.get(src) or (getattr(inner, "hidden", {}) or {}).get(src)
            if info is None:
                continue
            shape = info.shape
            if a is not None or b is not None:
                width = shape[-1] if len(shape) > 1 else 0
                lo, hi = (a or 0), (b if b is not None else width)
                shape = shape[:-1] + (max(0, min(hi, width) - min(lo, width)),)
            self.arrays[path] = ArrayInfo(shape, info.dtype, None, info.compression)
            self._views[path] = (src, a, b)
        for src in consumed:
            if src not in self._views and src not in contract.keys:
                self.arrays.pop(src, None)
                self.blocked.pop(src, None)
        if getattr(inner, "derived_clock", False) and "timestamps" not in self.arrays:
            n = _length(self.arrays)
            if n is not None:
                self._period = 1.0 / contract.control_hz
                self.arrays["timestamps"] = ArrayInfo((n,), "float64")

    def read(self, path: str) -> np.ndarray:
        if path in self._views:
            src, a, b = self._views[path]
            arr = self.inner.read(src)
            return arr if a is None and b is None else arr[..., a:b]
        if path == "timestamps" and self._period is not None:
            return np.arange(self.arrays["timestamps"].shape[0], dtype=np.float64) * self._period
        return self.inner.read(path)

    def read_slice(self, path: str, start: int, stop: int) -> np.ndarray:
        if path in self._views:
            src, a, b = self._views[path]
            arr = self.inner.read_slice(src, start, stop)
            return arr if a is None and b is None else arr[..., a:b]
        if path == "timestamps" and self._period is not None:
            return np.arange(start, stop, dtype=np.float64) * self._period
        return self.inner.read_slice(path, start, stop)

    def _whole(self, path: str) -> str | None:
        """The inner path a key presents whole (no slice), or None."""
        if path in self._views:
            src, a, b = self._views[path]
            return src if a is None and b is None else None
        return path

    def read_frames(self, path: str, indices) -> np.ndarray:
        src = self._whole(path)
        if src is None or (path == "timestamps" and self._period is not None):
            return super().read_frames(path, indices)
        return self.inner.read_frames(src, indices)

    def frame_times(self, path: str):
        fn, src = getattr(self.inner, "frame_times", None), self._whole(path)
        return fn(src) if fn is not None and src is not None else None

    def video_segment(self, path: str):
        return self.inner.video_segment(self._whole(path))

    def iter_video(self, path: str, size=None):
        return self.inner.iter_video(self._whole(path), size)

    def video_keys(self) -> list[str]:
        inner = set(getattr(self.inner, "video_keys", lambda: [])())
        return sorted(p for p in self.arrays if self._whole(p) in inner)

    def frame_digests(self, path: str):
        fn = getattr(self.inner, "frame_digests", None)
        if fn is None:
            return None
        if path in self._views:
            src, a, b = self._views[path]
            return fn(src) if a is None and b is None else None
        return fn(path)

    def close(self) -> None:
        self.inner.close()


def _length(arrays: dict[str, ArrayInfo]) -> int | None:
    from collections import Counter

    lengths = [
        info.frames for p, info in arrays.items() if p.split("/", 1)[0] in ("observations", "actions") and info.shape
    ]
    return Counter(lengths).most_common(1)[0][0] if lengths else None


def bind(episode: Episode, contract) -> Episode:
    needs_clock = getattr(episode, "derived_clock", False) and "timestamps" not in episode.arrays
    if not needs_clock and not any(spec.source for spec in contract.keys.values()):
        return episode
    return BoundEpisode(episode, contract)
