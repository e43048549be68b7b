"""Video-backed cameras: a video file's container index read without decoding, and its frames
decoded with PyAV (threaded), for one episode's segment of the file.

A LeRobot v2.1 camera keeps one MP4 per episode; v3.0 concatenates episodes in one file and
names each episode's ``[from_timestamp, to_timestamp)`` range. The *index* is what demuxing
the packets gives — each packet's presentation time and keyframe flag — which costs a read
of the file but no decoding: enough for frame counts, per-frame times and where the segment
can be cut. Decoding seeks to the keyframe before the segment and stops at its end, so a
worker never decodes (or holds) more than one batch of frames beyond the segment.

Every failure (no such stream, a codec this PyAV cannot decode, a truncated or corrupt
file) is a ``VideoError`` naming the file; the C1xx rules turn it into a finding.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from democli.errors import InputError

DECODE_THREADS = 2  # per worker: frame threading; workers already spread episodes over the cores
_INDEX_CACHE: dict[tuple, "VideoIndex"] = {}  # v3.0: thousands of episodes share a few files


class VideoError(ValueError):
    """A video file that cannot be indexed or decoded as asked; the message names the file."""


@dataclass(frozen=True)
class VideoIndex:
    """What the container says about a file's first video stream, without decoding."""

    codec: str
    width: int
    height: int
    times: np.ndarray  # (N,) float64 presentation times, seconds, sorted
    keyframes: np.ndarray  # (K,) float64 presentation times of the keyframes, sorted
    frame_s: float  # the nominal frame duration (1 / average rate), seconds
    digests: np.ndarray | None = None  # (N,) uint64 xxh3-64 of each frame's encoded packet, in ``times`` order

    def segment(self, start_s: float, stop_s: float | None) -> tuple[int, int]:
        """[first, stop) indices of the frames presented in ``[start_s, stop_s)``, half a frame of slack."""
        half = 0.5 * self.frame_s
        first = int(np.searchsorted(self.times, start_s - half, "left"))
        stop = len(self.times) if stop_s is None else int(np.searchsorted(self.times, stop_s - half, "left"))
        return first, max(first, stop)


def _av():
    try:
        import av
    except ImportError:
        raise VideoError("reading video-backed cameras needs PyAV: pip install av") from None
    return av


def _open(path: Path):
    from democli.safepath import h5_source

    av = _av()
    try:
        with h5_source(path) as name:  # the regular file safepath checked: a FIFO is refused, never opened
            container = av.open(name)
    except InputError as exc:
        raise VideoError(f"{path.name}: {exc.message.split(': ', 1)[-1]}") from None
    except (av.error.FFmpegError, OSError, ValueError) as exc:
        raise VideoError(f"{path.name}: cannot be opened as a video ({exc})") from None
    if not container.streams.video:
        container.close()
        raise VideoError(f"{path.name}: holds no video stream")
    return container


def read_index(path: Path) -> VideoIndex:
    """Demux every packet of the first video stream (no decoding): presentation times, keyframes
    and a digest of each packet's bytes (an episode's content hash covers its video through
    them); cached per file and mtime."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        raise VideoError(f"{path.name}: {exc.strerror or exc}") from None
    key = (str(path), st.st_mtime_ns, st.st_size)
    if key in _INDEX_CACHE:
        return _INDEX_CACHE[key]
    av = _av()
    container = _open(path)
    try:
        stream = container.streams.video[0]
        try:
            codec = stream.codec_context.codec.canonical_name  # av1, h264: not the decoder's name
        except Exception:
            raise VideoError(f"{path.name}: its codec cannot be decoded by this PyAV build") from None
        tb = float(stream.time_base)
        rate = stream.average_rate or stream.guessed_rate
        import xxhash

        times, keys, digests = [], [], []
        try:
            for packet in container.demux(stream):
                if packet.pts is None:
                    continue  # the flush packet
                t = packet.pts * tb
                times.append(t)
                digests.append(xxhash.xxh3_64_intdigest(bytes(packet)))
                if packet.is_keyframe:
                    keys.append(t)
        except av.error.FFmpegError as exc:
            raise VideoError(f"{path.name}: the container is corrupt after {len(times)} packets ({exc})") from None
        order = np.argsort(np.asarray(times, dtype=np.float64), kind="stable")
        index = VideoIndex(
            codec,
            int(stream.codec_context.width),
            int(stream.codec_context.height),
            np.asarray(times, dtype=np.float64)[order],
            np.asarray(sorted(keys), dtype=np.float64),
            1.0 / float(rate) if rate else (float(np.median(np.diff(np.sort(times)))) if len(times) > 1 else 0.0),
            np.asarray(digests, dtype=np.uint64)[order],
        )
    finally:
        container.close()
    if len(_INDEX_CACHE) > 64:
        _INDEX_CACHE.clear()
    _INDEX_CACHE[key] = index
    return index


def decode(
    path: Path,
    start_s: float,
    stop_s: float | None,
    *,
    gray: bool = False,
    size: tuple[int, int] | None = None,
    luma_step: int | None = None,
    threads: int = DECODE_THREADS,
) -> Iterator[tuple[float, np.ndarray]]:
    """(presentation time, frame) for the frames presented in ``[start_s, stop_s)`` (half a frame
    of slack, as ``VideoIndex.segment``): RGB (H, W, 3) uint8, or luminance (H, W) with ``gray``;
    resized to ``size`` = (H, W) when given; or, with ``luma_step``, ``luma`` of every
    ``luma_step``-th pixel and row (the decoded Y plane itself: no conversion, no scaler). Seeks
    to the keyframe at or before ``start_s``."""
    av = _av()
    path = Path(path)
    container = _open(path)
    try:
        stream = container.streams.video[0]
        stream.thread_type = "FRAME"
        stream.codec_context.thread_count = max(1, int(threads))
        tb = float(stream.time_base)
        rate = stream.average_rate or stream.guessed_rate
        half = 0.5 / float(rate) if rate else 0.0
        fmt = "gray" if gray else "rgb24"
        kw = {} if size is None else {"height": int(size[0]), "width": int(size[1])}
        try:
            if start_s > half:
                container.seek(max(0, int((start_s - half) / tb)), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = frame.pts * tb
                if t < start_s - half:
                    continue
                if stop_s is not None and t >= stop_s - half:
                    break
                yield t, luma(frame, luma_step) if luma_step else frame.to_ndarray(format=fmt, **kw)
        except av.error.FFmpegError as exc:
            raise VideoError(f"{path.name}: decoding failed near {start_s:.3f} s ({exc})") from None
    finally:
        container.close()


def keyframe_picks(index: VideoIndex, first: int, stop: int, count: int) -> np.ndarray:
    """``count`` frame indices of the segment ``[first, stop)`` (relative to ``first``) spread
    over it as evenly as its keyframes allow: each even position moved to the nearest keyframe
    (a keyframe decodes alone, so a sample costs one frame, not the run from the keyframe
    before it). Positions without a keyframe in the segment stay where they are."""
    n = stop - first
    if n <= 0 or count <= 0:
        return np.zeros(0, dtype=int)
    even = np.unique(np.linspace(0, n - 1, min(n, count)).round().astype(int))
    times = index.times[first:stop]
    keys = np.flatnonzero(np.isin(times, index.keyframes))
    if not len(keys):
        return even
    pos = np.clip(np.searchsorted(keys, even), 1, len(keys) - 1) if len(keys) > 1 else np.zeros(len(even), int)
    lo, hi = keys[np.maximum(pos - 1, 0)], keys[pos]
    picks = np.where(np.abs(lo - even) <= np.abs(hi - even), lo, hi)
    return np.unique(picks)


def decode_at(
    path: Path,
    times: np.ndarray,
    *,
    size: tuple[int, int] | None = None,
    luma_step: int | None = None,
    frame_s: float,
) -> Iterator[tuple[float, np.ndarray]]:
    """The frames presented at ``times`` (sorted seconds, from the container index): RGB, resized
    to ``size`` = (H, W) when given; or, with ``luma_step``, the luminance of every
    ``luma_step``-th pixel of every ``luma_step``-th row as float32 0-255 (``luma``). The file is
    opened once, seeked once per wanted frame that is not a few frames ahead of the last one
    decoded, with one decoder thread (frame threading would decode ahead of every seek for
    nothing). A seek aims at the wanted frame's own time, so a keyframe decodes alone (aiming
    half a frame early would land on the keyframe before it and decode the run between); when
    the demuxer lands after the frame (its index keyed by decoding times), it seeks again
    earlier."""
    av = _av()
    path = Path(path)
    container = _open(path)
    try:
        stream = container.streams.video[0]
        stream.codec_context.thread_count = 1
        tb = float(stream.time_base)
        half = 0.5 * frame_s
        kw = {} if size is None else {"height": int(size[0]), "width": int(size[1])}
        frames = None
        last = -np.inf

        def seek(t: float):
            """Frames decoded from the keyframe at or before ``t``: aimed at ``t`` itself, then
            earlier (half a frame, a second, the start) while the first frame out lies after ``t``."""
            for back in (0.0, half, 1.0, None):
                target = 0 if back is None else max(0, int(round((t - back) / tb)))
                container.seek(target, stream=stream, backward=True, any_frame=False)
                decoded = container.decode(stream)
                for head in decoded:
                    if head.pts is not None:
                        break
                else:
                    return iter(())
                if head.pts * tb <= t + half or back is None or target == 0:
                    return itertools.chain((head,), decoded)
            raise AssertionError("unreachable")  # the last try seeks to the start

        try:
            for t in times:
                t = float(t)
                if frames is None or t - last > 4 * frame_s:
                    frames = seek(t)
                for frame in frames:
                    if frame.pts is None:
                        continue
                    last = frame.pts * tb
                    if last >= t - half:
                        break
                else:
                    raise VideoError(f"{path.name}: no frame decodes at {t:.3f} s")
                if last > t + half:
                    raise VideoError(
                        f"{path.name}: the frame at {t:.3f} s does not decode (the next is at {last:.3f} s)"
                    )
                yield last, luma(frame, luma_step) if luma_step else frame.to_ndarray(format="rgb24", **kw)
        except av.error.FFmpegError as exc:
            raise VideoError(f"{path.name}: decoding failed near {last:.3f} s ({exc})") from None
    finally:
        container.close()


RGB_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def luma(frame, step: int) -> np.ndarray:
    """A decoded frame's luminance, 0-255 float32, on every ``step``-th pixel and row. For the
    planar YUV formats video codecs decode to, that is the Y plane itself (limited-range Y'
    16-235 stretched to 0-255), read without any colour conversion; other formats go through
    RGB and ``0.299 R + 0.587 G + 0.114 B``."""
    name = frame.format.name
    if name.startswith(("yuv", "yuvj", "gray", "nv12")) and "p10" not in name and "p12" not in name:
        plane = frame.planes[0]
        y = np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)[
            : frame.height : step, : frame.width : step
        ]
        y = y.astype(np.float32)
        if not name.startswith("yuvj") and int(getattr(frame, "color_range", 0) or 0) != 2:  # 2: full range
            y = np.clip((y - 16.0) * (255.0 / 219.0), 0.0, 255.0)
        return y
    rgb = frame.to_ndarray(format="rgb24")[::step, ::step]
    return rgb.astype(np.float32) @ RGB_LUMA


def segment_parts(episode, path: str) -> list[bytes]:
    """A video-backed key's share of its episode's content hash: per frame of the episode's
    segment, its encoded packet's digest and its presentation time from the episode's start
    (container index, nothing decoded). A video that cannot be indexed is its error's text
    (C101 names it), so the hash is still defined and still changes when the file does."""
    try:
        _file, index, (t0, t1) = episode.video_segment(path)
    except VideoError as exc:
        return [f"unreadable: {exc}".encode()]
    first, stop = index.segment(t0, t1)
    times = np.asarray(index.times[first:stop] - t0, dtype="<f8")
    return [int(d).to_bytes(8, "little") + t.tobytes() for d, t in zip(index.digests[first:stop], times)]
