"""MP4 video for the LeRobot export, encoded with PyAV the way lerobot 0.6.1 does it (yuv420p,
GOP 2, CRF 30; libsvtav1 by default, h264 as an option).

A camera's file holds episodes back to back as one stream at ``control_hz``: frame ``k`` of
the file has presentation time ``k / fps``, so an episode starting at file frame ``s`` has
``from_timestamp = s / fps`` and lerobot's query ``from_timestamp + i / fps`` lands on its
frame ``i`` exactly. A file rolls over at the size limit, as lerobot's own writer does.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np

GOP = 2
CRF = 30
ENCODERS = {"libsvtav1": "libsvtav1", "h264": "libx264"}
BYTES_PER_PIXEL_FRACTION = 50  # an encoded frame is taken as 1/50 of its pixels' bytes, to roll files


def _av():
    try:
        import av
    except ImportError:
        from democli.errors import UsageError

        raise UsageError("--video needs PyAV, which is not installed",
                         hint="pip install av (a dependency of democli), or export without --video (PNG images)") from None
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
        return {f"{k}/chunk_index": place[0], f"{k}/file_index": place[1],
                f"{k}/from_timestamp": start / self.hz, f"{k}/to_timestamp": self.frame / self.hz}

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
                if place != current:
                    if container is not None:
                        self._finish(container, stream)
                    path = self._path(place)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    container = self.av.open(str(path), "w")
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
        for packet in stream.encode(None):
            container.mux(packet)
        container.close()

    def close(self) -> None:
        if self.thread.is_alive():
            self.queue.put(None)
            self.thread.join()
        if self.error is not None:
            raise self.error
