"""export --image-size HxW: every exported camera resized, in one place every exporter reads through.

The resize is an area average (numpy only): output pixel ``(i, j)`` is the mean of the source
over the rectangle it covers, rows ``[i*h/H, (i+1)*h/H)`` by columns ``[j*w/W, (j+1)*w/W)``,
partly covered pixels weighted by the covered fraction. It is separable (rows, then columns),
computed in float64 from running sums and rounded half up to the source's integer dtype, so a
reduction by a whole factor gives the exact block means and an enlargement by a whole factor
repeats each pixel. ``--image-fit`` chooses how the aspect ratio is treated:

- ``pad`` (default): the whole image scaled by one factor to fit inside HxW, centred, the rest
  zero (black; for depth, no reading);
- ``crop``: the centred region of the source with HxW's aspect ratio, scaled to fill HxW;
- ``stretch``: the whole image scaled to HxW, each axis by its own factor.

A camera already HxW is not touched. ``Resized`` is the episode view: reading a camera's path
gives its resized frames, and ``arrays`` says their new shape, so the statistics, every writer
and the format's metadata (shapes in LeRobot's info.json, RLDS features, zarr arrays) see what is
exported and only that (docs/export.md).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

FITS = ("pad", "crop", "stretch")
BATCH = 8  # frames resized at a time: a float64 copy of a batch, never of an episode


def parse_size(text: str) -> tuple[int, int]:
    """``"HxW"`` as (H, W); ValueError with the message for the user."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise ValueError(f"--image-size takes HEIGHTxWIDTH in pixels, such as 224x224; got {text!r}")
    h, w = int(m.group(1)), int(m.group(2))
    if h > 8192 or w > 8192:
        raise ValueError(f"--image-size {h}x{w} is over 8192 pixels on a side")
    return h, w


@dataclass(frozen=True)
class Placement:
    """How one camera's (h, w) frames become (H, W): a crop of the source, the size it is scaled
    to, and where that lands in the output (the rest is padding)."""

    source: tuple[int, int]
    size: tuple[int, int]
    fit: str
    crop: tuple[int, int, int, int]  # top, left, height, width of the source region used
    scaled: tuple[int, int]  # the region's size after scaling
    offset: tuple[int, int]  # top, left of the scaled region in the output

    @property
    def identity(self) -> bool:
        return self.source == self.size

    def info(self) -> dict[str, Any]:
        (top, left), (sh, sw), (h, w) = self.offset, self.scaled, self.size
        return {
            "from": list(self.source),
            "to": list(self.size),
            "fit": self.fit,
            "crop": list(self.crop),
            "scaled": list(self.scaled),
            "pad": {"top": top, "bottom": h - sh - top, "left": left, "right": w - sw - left},
        }


def place(source: tuple[int, int], size: tuple[int, int], fit: str) -> Placement:
    h0, w0 = int(source[0]), int(source[1])
    h, w = size
    crop = (0, 0, h0, w0)
    scaled, offset = (h, w), (0, 0)
    if fit == "pad":
        if w0 * h > w * h0:  # the source is wider: full width
            scaled = (max(1, round(h0 * w / w0)), w)
        else:
            scaled = (h, max(1, round(w0 * h / h0)))
        offset = ((h - scaled[0]) // 2, (w - scaled[1]) // 2)
    elif fit == "crop":
        if w0 * h > w * h0:  # the source is wider: its centre columns
            cw = max(1, round(h0 * w / h))
            crop = (0, (w0 - cw) // 2, h0, cw)
        else:
            ch = max(1, round(w0 * h / w))
            crop = ((h0 - ch) // 2, 0, ch, w0)
    elif fit != "stretch":
        raise ValueError(f"--image-fit must be one of {', '.join(FITS)}; got {fit!r}")
    return Placement((h0, w0), (h, w), fit, crop, scaled, offset)


def _area_axis(x: np.ndarray, n_out: int, axis: int) -> np.ndarray:
    """Area sums of ``x`` along ``axis`` over ``n_out`` equal intervals, not yet divided by the
    interval's length: sums of integers over whole pixels stay exact (integers; else float64).

    Interval ``i`` is ``[i * n / n_out, (i + 1) * n / n_out)``; it covers at most
    ``ceil(n / n_out) + 1`` source pixels from ``floor(i * n / n_out)`` on, each weighted by the
    length of it covered (1 for a whole pixel). A whole factor is plain block sums."""
    n = x.shape[axis]
    if n == n_out:
        return x
    if n % n_out == 0:  # every f-th row (or column) added: strided views, no copy of the input
        f = n // n_out
        acc = (np.uint32 if x.dtype.itemsize <= 2 else np.int64) if x.dtype.kind in "ui" else np.float64
        pick = [slice(None)] * x.ndim
        pick[axis] = slice(0, None, f)
        out = x[tuple(pick)].astype(acc)
        for tap in range(1, f):
            pick[axis] = slice(tap, None, f)
            out += x[tuple(pick)]
        return out
    edges = np.arange(n_out + 1) * n / n_out
    lo, hi = edges[:-1], edges[1:]
    first = np.floor(lo).astype(np.int64)
    along = [1] * x.ndim
    along[axis] = n_out
    out = None
    for tap in range(-(-n // n_out) + 1):
        j = first + tap
        weight = np.clip(np.minimum(hi, j + 1) - np.maximum(lo, j), 0.0, None)
        if not weight.any():
            continue
        term = np.take(x, np.minimum(j, n - 1), axis=axis) * weight.reshape(along)
        out = term if out is None else out + term
    return out


def area_resize(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(T, h, w, ...) frames area-averaged to (T, H, W, ...), in the source's dtype."""
    frames = np.asarray(frames)
    h, w = frames.shape[1:3]
    x = _area_axis(_area_axis(frames, size[0], 1), size[1], 2)
    # one division by the covered area, h*w / (H*W): a block mean of integers is then correctly
    # rounded, and a mean that is exactly a half rounds up, not to whichever side float error says
    x = x.astype(np.float64) * (size[0] * size[1]) / (h * w)
    if frames.dtype.kind in "ui":
        info = np.iinfo(frames.dtype)
        x = np.clip(np.floor(x + 0.5), info.min, info.max)
    return x.astype(frames.dtype)


def fit_frames(frames: np.ndarray, p: Placement) -> np.ndarray:
    """(T, h, w, ...) frames placed as ``p`` says: cropped, area-resized, padded with zeros."""
    frames = np.asarray(frames)
    if frames.shape[1:3] != p.source:
        p = place(frames.shape[1:3], p.size, p.fit)  # a frame of another size than declared (S102's business)
    if p.identity:
        return frames
    top, left, ch, cw = p.crop
    region = frames[:, top : top + ch, left : left + cw]
    out = np.zeros((len(frames), *p.size, *frames.shape[3:]), dtype=frames.dtype)
    (ot, ol), (sh, sw) = p.offset, p.scaled
    for start in range(0, len(frames), BATCH):
        out[start : start + BATCH, ot : ot + sh, ol : ol + sw] = area_resize(region[start : start + BATCH], (sh, sw))
    return out


def plans(layout, size: tuple[int, int] | None, fit: str) -> dict[str, Placement]:
    """The placement of every exported camera that is not already ``size`` (by dataset path)."""
    if size is None:
        return {}
    out = {}
    for path, cam in layout.images:
        shape = layout.image_shapes[cam]
        p = place(tuple(shape[:2]), size, fit)
        if not p.identity:
            out[path] = p
    return out


def resized_layout(layout, size: tuple[int, int] | None):
    """The layout with every camera's shape as exported."""
    if size is None:
        return layout
    shapes = {cam: (*size, *tuple(s[2:])) for cam, s in layout.image_shapes.items()}
    return replace(layout, image_shapes=shapes)


class Resized:
    """An opened episode whose camera paths in ``placements`` read as resized frames; every other
    path, and everything else about the episode, as it is."""

    def __init__(self, episode, placements: dict[str, Placement]):
        self._episode, self._placements = episode, placements
        self.arrays = dict(episode.arrays)
        for path, p in placements.items():
            a = episode.arrays.get(path)
            if a is not None and len(a.shape) >= 3:
                self.arrays[path] = replace(a, shape=(a.shape[0], *p.size, *a.shape[3:]))

    def __getattr__(self, name: str):
        return getattr(self._episode, name)

    def _fit(self, path: str, value: np.ndarray) -> np.ndarray:
        p = self._placements.get(path)
        value = np.asarray(value)
        return value if p is None or value.ndim < 3 else fit_frames(value, p)

    def read(self, path: str) -> np.ndarray:
        return self._fit(path, self._episode.read(path))

    def read_slice(self, path: str, start: int, stop: int) -> np.ndarray:
        return self._fit(path, self._episode.read_slice(path, start, stop))

    def iter_frames(self, path: str, batch: int = 16):
        for block in self._episode.iter_frames(path, batch):
            yield self._fit(path, block)

    def __enter__(self) -> "Resized":
        self._episode.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._episode.__exit__(*exc)
