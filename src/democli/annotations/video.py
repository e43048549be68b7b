"""Per-episode review video for Label Studio: cameras side by side, H.264 in MP4.

H.264 (libx264, yuv420p) because Label Studio plays video in the browser and recommends
it; settings chosen so the same frames give the same bytes in any process, in any order.
"""

from __future__ import annotations

import io
from fractions import Fraction

import numpy as np

# Constant quantiser and no macroblock-tree lookahead: with x264's default rate control the
# bytes of one clip depend on what the process encoded before it, so the same episode would
# encode differently on another worker. veryfast: quick, and small for these small frames.
OPTIONS = {"preset": "veryfast", "qp": "23", "threads": "1", "x264-params": "mbtree=0:rc-lookahead=0"}


def check_encoder() -> None:
    from democli.exporters.video import _av

    av = _av()
    if "libx264" not in av.codecs_available:
        from democli.errors import UsageError

        raise UsageError(
            "this PyAV build has no libx264 (H.264) encoder, which browsers need",
            hint="install PyAV's wheels (pip install av), or pass --no-video",
        )


def side_by_side(streams: list[np.ndarray]) -> np.ndarray:
    """(T, H, W, 3) streams → one (T, H', W', 3) array, padded to even sizes for yuv420p."""
    n = min(len(s) for s in streams)
    h = max(s.shape[1] for s in streams)
    parts = [np.pad(s[:n], ((0, 0), (0, h - s.shape[1]), (0, 0), (0, 0))) for s in streams]
    frames = np.concatenate(parts, axis=2)
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
    if pad_h or pad_w:
        frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)))
    return np.ascontiguousarray(frames)


def encode(frames: np.ndarray, fps: float) -> bytes:
    from democli.exporters.video import _av

    av = _av()
    buf = io.BytesIO()
    rate = Fraction(fps).limit_denominator(1000)
    with av.open(buf, "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=rate, options=OPTIONS)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = "yuv420p"
        # PyAV asks for automatic threading unless told otherwise; threads split the work
        # by timing, and the bytes must not depend on it.
        stream.codec_context.thread_count = 1
        stream.codec_context.thread_type = "NONE"
        for i, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts = i
            vf.time_base = 1 / rate
            for packet in stream.encode(vf):
                container.mux(packet)
        for packet in stream.encode(None):
            container.mux(packet)
    return buf.getvalue()
