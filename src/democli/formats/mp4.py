"""Frame count and duration of an MP4's video track, from its boxes alone (nothing is decoded).

Reads the ISO base media file format box tree: moov → trak → mdia → (mdhd: timescale and
duration; hdlr: the track kind; minf → stbl → stts: samples and their durations). Enough to
compare a LeRobot dataset's videos with its metadata without a decoder.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

CONTAINERS = {b"moov", b"trak", b"mdia", b"minf", b"stbl", b"edts"}
MAX_BOXES = 100_000  # a hostile file cannot make the walk run forever


class Mp4Error(ValueError):
    """The file is not an MP4 whose video track can be measured."""


@dataclass(frozen=True)
class VideoFacts:
    frames: int
    duration_s: float

    @property
    def fps(self) -> float | None:
        return self.frames / self.duration_s if self.duration_s > 0 else None


def _boxes(data: bytes, start: int, end: int):
    pos = start
    while pos + 8 <= end:
        size, kind = struct.unpack_from(">I4s", data, pos)
        header = 8
        if size == 1:
            if pos + 16 > end:
                raise Mp4Error("truncated box header")
            size = struct.unpack_from(">Q", data, pos + 8)[0]
            header = 16
        elif size == 0:
            size = end - pos
        if size < header or pos + size > end:
            raise Mp4Error(f"box {kind!r} at byte {pos} runs past its parent")
        yield kind, pos + header, pos + size
        pos += size


def _video_track(data: bytes, start: int, end: int, budget: list[int]):
    """(timescale, duration, frames) of the first video track below [start, end)."""
    for kind, body, stop in _boxes(data, start, end):
        budget[0] -= 1
        if budget[0] < 0:
            raise Mp4Error("too many boxes")
        if kind == b"trak":
            found = _track(data, body, stop, budget)
            if found is not None:
                return found
        elif kind == b"moov":
            found = _video_track(data, body, stop, budget)
            if found is not None:
                return found
    return None


def _track(data: bytes, start: int, end: int, budget: list[int]):
    facts: dict[str, int] = {}
    is_video = False

    def walk(s: int, e: int) -> None:
        nonlocal is_video
        for kind, body, stop in _boxes(data, s, e):
            budget[0] -= 1
            if budget[0] < 0:
                raise Mp4Error("too many boxes")
            if kind in CONTAINERS:
                walk(body, stop)
            elif kind == b"hdlr" and stop - body >= 12:
                is_video = data[body + 8 : body + 12] == b"vide"
            elif kind == b"mdhd":
                version = data[body]
                if version == 1:
                    facts["timescale"], facts["duration"] = struct.unpack_from(">IQ", data, body + 20)
                else:
                    facts["timescale"], facts["duration"] = struct.unpack_from(">II", data, body + 12)
            elif kind == b"stts":
                count = struct.unpack_from(">I", data, body + 4)[0]
                if body + 8 + 8 * count > stop:
                    raise Mp4Error("truncated stts box")
                pairs = struct.unpack_from(f">{2 * count}I", data, body + 8)
                facts["frames"] = sum(pairs[0::2])

    walk(start, end)
    if not is_video or "timescale" not in facts or "frames" not in facts:
        return None
    return facts["timescale"], facts["duration"], facts["frames"]


def _top_boxes(fh, end: int, budget: list[int]):
    """(kind, start, size) of the file's top-level boxes, read from their headers alone (the
    media data, most of the file, is skipped, so memory does not grow with the video)."""
    pos = 0
    while pos + 8 <= end:
        budget[0] -= 1
        if budget[0] < 0:
            raise Mp4Error("too many boxes")
        fh.seek(pos)
        head = fh.read(16)
        size, kind = struct.unpack_from(">I4s", head, 0)
        header = 8
        if size == 1:
            if pos + 16 > end:
                raise Mp4Error("truncated box header")
            size = struct.unpack_from(">Q", head, 8)[0]
            header = 16
        elif size == 0:
            size = end - pos
        if size < header or pos + size > end:
            raise Mp4Error(f"box {kind!r} at byte {pos} runs past its parent")
        yield kind, pos, size
        pos += size


def video_facts(path: Path) -> VideoFacts:
    """Frames and duration of the first video track. Only the ``moov`` box (the sample tables)
    is read into memory; the media data is skipped by seeking over it."""
    from democli.safepath import open_regular

    found = None
    budget = [MAX_BOXES]
    with open(open_regular(path, follow_symlinks=True), "rb") as fh:  # a FIFO or device: refused, never read
        end = os.fstat(fh.fileno()).st_size
        for kind, start, size in _top_boxes(fh, end, budget):
            if kind not in (b"moov", b"trak"):
                continue
            fh.seek(start)
            data = fh.read(size)
            if len(data) != size:
                raise Mp4Error(f"box {kind!r} at byte {start} runs past the end of the file")
            found = _video_track(data, 0, len(data), budget)
            if found is not None:
                break
    if found is None:
        raise Mp4Error(f"{path}: no measurable video track (moov/trak with mdhd and stts)")
    timescale, duration, frames = found
    if timescale <= 0:
        raise Mp4Error(f"{path}: video track timescale is {timescale}")
    return VideoFacts(frames=int(frames), duration_s=duration / timescale)
