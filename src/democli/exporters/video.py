"""MP4 video for the LeRobot export, encoded with PyAV the way lerobot 0.6.1 does it (yuv420p,
GOP 2, CRF 30; libsvtav1 by default, h264 as an option).

A camera's file holds episodes back to back as one stream at ``control_hz``: frame ``k`` of
the file has presentation time ``k / fps``, so an episode starting at file frame ``s`` has
``from_timestamp = s / fps`` and lerobot's query ``from_timestamp + i / fps`` lands on its
frame ``i`` exactly. A file rolls over at the size limit, as lerobot's own writer does.

Stream copy. When every exported episode's camera is itself a video segment (a LeRobot
input) that can be cut on keyframes — it starts on a keyframe and ends where the file or the
next keyframe does, its frames sit on the ``1 / fps`` grid, one per exported row, and every
segment shares one codec, frame size and the codec ``--codec`` asks for — the packets are
copied without re-encoding (bit-identical frames, and many times faster). Otherwise the
frames are decoded and re-encoded, and ``copy_plan`` says why (the export report carries it).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

GOP = 2
CRF = 30
ENCODERS = {"libsvtav1": "libsvtav1", "h264": "libx264"}
BYTES_PER_PIXEL_FRACTION = 50  # an encoded frame is taken as 1/50 of its pixels' bytes, to roll files
DECODED_CODECS = {"libsvtav1": ("av1",), "h264": ("h264",)}  # the source codecs each --codec copies
GRID_TOLERANCE_S = 1e-6


@dataclass(frozen=True)
class CopyPlan:
    """Whether one camera's episodes are copied as encoded packets, and why not when they are not."""

    codec: str | None  # the source codec when copied
    reason: str | None  # None when copied


def copy_plan(job, path: str, episodes) -> CopyPlan:
    """Stream copy is possible for camera ``path`` when every episode's segment can be cut on
    keyframes and matches what the export writes (module docstring); else the first reason not."""
    import numpy as np

    from democli.formats.video import VideoError

    want = DECODED_CODECS.get(job.codec, ())
    if path in job.resize:
        p = job.resize[path]
        return CopyPlan(
            None,
            f"{path} is resized from {p.source[0]}x{p.source[1]} to {p.size[0]}x{p.size[1]} (--image-size): "
            "its frames are decoded, resized and re-encoded",
        )
    if job.stride > 1:
        return CopyPlan(None, f"--fps keeps every {job.stride}th frame: the frames are decoded and re-encoded")
    shape = None
    for info in episodes:
        with job.open(info.id) as ep:
            if path not in (getattr(ep, "video_keys", lambda: [])()):
                return CopyPlan(None, f"{info.id}: {path} is not stored as video")
            try:
                _file, index, (t0, t1) = ep.video_segment(path)
            except VideoError as exc:
                return CopyPlan(None, f"{info.id}: {exc}")
            first, stop = index.segment(t0, t1)
            rows = ep.arrays[path].frames
        if index.codec not in want:
            return CopyPlan(None, f"{info.id}: {path} is {index.codec}, --codec {job.codec} asks for another codec")
        if shape is None:
            shape = (index.codec, index.width, index.height)
        elif shape != (index.codec, index.width, index.height):
            return CopyPlan(
                None,
                f"{info.id}: {path} is {index.codec} {index.width}x{index.height}, an earlier "
                f"episode {shape[0]} {shape[1]}x{shape[2]}: one file cannot hold both",
            )
        if stop - first != rows:
            return CopyPlan(None, f"{info.id}: the video holds {stop - first} frames for {rows} rows")
        times = index.times[first:stop]
        keys = index.keyframes
        if not len(times) or not np.isclose(keys, times[0], atol=GRID_TOLERANCE_S).any():
            return CopyPlan(None, f"{info.id}: its segment does not start on a keyframe")
        if stop < len(index.times) and not np.isclose(keys, index.times[stop], atol=GRID_TOLERANCE_S).any():
            return CopyPlan(None, f"{info.id}: the next segment does not start on a keyframe")
        grid = times[0] + np.arange(len(times)) / job.layout.hz
        if not np.allclose(times, grid, rtol=0, atol=GRID_TOLERANCE_S):
            return CopyPlan(None, f"{info.id}: its frames are not on the {job.layout.hz:g} Hz grid")
    return CopyPlan(shape[0] if shape else None, None)


def _av():
    try:
        import av
    except ImportError:
        from democli.errors import UsageError

        raise UsageError(
            "--video needs PyAV, which is not installed",
            hint="pip install av (a dependency of democli), or export without --video (PNG images)",
        ) from None
    return av


class VideoFiles:
    """One camera's video files. Encoding runs on a thread of its own (PyAV releases the GIL), so
    cameras encode in parallel with each other and with reading the next episode; where an
    episode goes is decided here, from frame counts alone, so the files do not depend on timing."""

    def __init__(self, root: Path, key: str, hz: float, codec: str, limit_mb: float):
        import queue
        import threading

        from democli.exporters.lerobot import VIDEO_PATH, _Files

        self.av = _av()
        self.root, self.key, self.hz, self.codec = Path(root), key, hz, codec
        self.template = VIDEO_PATH
        self.files = _Files(limit_mb)
        self.placed: tuple[int, int] | None = None
        self.frame = 0  # frames placed in the current file
        self.error: BaseException | None = None
        self.queue: queue.Queue = queue.Queue(maxsize=4)
        self.thread = threading.Thread(target=self._run, name=f"encode {key}", daemon=True)
        self.thread.start()

    def _path(self, place: tuple[int, int]) -> Path:
        return self.root / self.template.format(video_key=self.key, chunk_index=place[0], file_index=place[1])

    def add(self, frames: np.ndarray) -> dict:
        """Queue one episode's (T, H, W, 3) uint8 frames; returns its episode-metadata columns."""
        if self.error is not None:
            raise self.error
        frames = np.asarray(frames)
        place = self.files.place(int(frames.nbytes // BYTES_PER_PIXEL_FRACTION) + 1)
        if place != self.placed:
            self.placed, self.frame = place, 0
        start = self.frame
        self.frame += len(frames)
        self.queue.put((place, frames))
        k = f"videos/{self.key}"
        return {
            f"{k}/chunk_index": place[0],
            f"{k}/file_index": place[1],
            f"{k}/from_timestamp": start / self.hz,
            f"{k}/to_timestamp": self.frame / self.hz,
        }

    def add_copy(self, episode, path: str, frames: int) -> dict:
        """Queue one episode's encoded segment of ``path`` for copying; its metadata columns."""
        if self.error is not None:
            raise self.error
        file, index, (t0, t1) = episode.video_segment(path)
        first, stop = index.segment(t0, t1)
        place = self.files.place(int(frames * index.width * index.height * 3 // BYTES_PER_PIXEL_FRACTION) + 1)
        if place != self.placed:
            self.placed, self.frame = place, 0
        start = self.frame
        self.frame += frames
        self.queue.put(
            (
                place,
                (
                    "copy",
                    file,
                    float(index.times[first]),
                    float(index.times[stop]) if stop < len(index.times) else None,
                    start,
                ),
            )
        )
        k = f"videos/{self.key}"
        return {
            f"{k}/chunk_index": place[0],
            f"{k}/file_index": place[1],
            f"{k}/from_timestamp": start / self.hz,
            f"{k}/to_timestamp": self.frame / self.hz,
        }

    def _copy(self, container, stream, job):
        """Mux one segment's packets, presentation times moved so its frame ``i`` sits at
        ``(start + i) / fps`` in this file."""
        _kind, file, t0, t1, start = job
        with self.av.open(str(file)) as src:
            ss = src.streams.video[0]
            if stream is None:
                stream = container.add_stream_from_template(ss, opaque=True)  # remux: no encoder needed
            tb = ss.time_base
            shift = int(round((start / self.hz - t0) / float(tb)))
            half = 0.25 / self.hz
            if t0 > half:
                src.seek(int((t0 - half) / tb), stream=ss, backward=True)
            started = False
            for packet in src.demux(ss):
                if packet.pts is None:
                    continue
                t = float(packet.pts * tb)
                if not started:
                    if not packet.is_keyframe or t < t0 - half:
                        continue
                    started = True
                elif t1 is not None and packet.is_keyframe and t >= t1 - half:
                    break
                packet.pts += shift
                if packet.dts is not None:
                    packet.dts += shift
                packet.stream = stream
                container.mux(packet)
        return stream

    def _run(self) -> None:
        container = stream = None
        current = None
        pts = 0
        rate = Fraction(self.hz).limit_denominator(1000)
        try:
            while True:
                job = self.queue.get()
                if job is None:
                    break
                place, frames = job
                copying = isinstance(frames, tuple)
                if place != current:
                    if container is not None:
                        self._finish(container, stream)
                    path = self._path(place)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    container = self.av.open(str(path), "w")
                    if copying:
                        current, stream = place, None
                if copying:
                    stream = self._copy(container, stream, frames)
                    continue
                if place != current:
                    options = {"g": str(GOP), "crf": str(CRF)}
                    if self.codec == "libsvtav1":
                        options["svtav1-params"] = "lp=1"  # one thread per file: same frames, same bytes
                    else:
                        options["threads"] = "1"
                    stream = container.add_stream(ENCODERS[self.codec], rate=rate, options=options)
                    stream.width, stream.height = frames.shape[2], frames.shape[1]
                    stream.pix_fmt = "yuv420p"
                    current, pts = place, 0
                for f in frames:
                    vf = self.av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
                    vf.pts = pts
                    vf.time_base = 1 / rate
                    for packet in stream.encode(vf):
                        container.mux(packet)
                    pts += 1
            if container is not None:
                self._finish(container, stream)
        except BaseException as exc:  # raised in the driver by add() or close()
            self.error = exc
            while self.queue.get() is not None:  # let the driver finish queueing
                pass

    @staticmethod
    def _finish(container, stream) -> None:
        if stream is not None and stream.codec_context.is_encoder:
            for packet in stream.encode(None):
                container.mux(packet)
        container.close()

    def close(self) -> None:
        if self.thread.is_alive():
            self.queue.put(None)
            self.thread.join()
        if self.error is not None:
            raise self.error
