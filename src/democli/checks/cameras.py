"""C: cameras — C1xx decoding and timing of video-backed cameras against the control clock,
C2xx what any camera shows (video or HDF5 image stream): frozen, black or blank, saturated;
C3xx across cameras: capture times of one control frame apart.

Cost levels. By default a video is checked from its container index (frame count and every
frame's presentation time, no decoding) plus ``SAMPLE_FRAMES`` decoded frames spread over the
episode, each at the keyframe nearest its even position (one decoded frame a sample); an HDF5
image stream gets the same even sample. ``--deep`` decodes every frame, which
frozen-run detection needs (C201 runs only then). Frames are streamed a batch at a time and
reduced to a small luminance image (``LUMA_STEP`` × smaller), so memory does not grow with the
episode. Thresholds live in the contract's ``quality.cameras`` (defaults in
``contract.CAMERA_DEFAULTS``).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import TYPE_CHECKING

from democli.checks.base import Hit, frames_text, rule, run_hits

if TYPE_CHECKING:
    import numpy as np

    from democli.checks.view import EpisodeView

SAMPLE_FRAMES = 8  # decoded per camera and episode at the default level
LUMA_STEP = 4  # luminance is measured on every 4th pixel of every 4th row
BATCH = 32  # frames decoded per step with --deep
MOVING_FRACTION = 0.05  # C201: a state or action dimension moving over 5% of its episode range
_SCANS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def threshold(view: EpisodeView, name: str) -> float:
    from democli.contract import CAMERA_DEFAULTS

    return float(getattr(view.contract, "camera_quality", {}).get(name, CAMERA_DEFAULTS[name]))


def cameras(view: EpisodeView) -> list[str]:
    """Observation keys holding colour or grey 8-bit frames, of the episode's length."""
    out = []
    for path in view.episode.paths("observations"):
        info = view.episode.arrays[path]
        if not view.is_image(path) or info.dtype != "uint8" or not view.length_ok(path):
            continue
        fs = info.frame_shape
        if len(fs) == 2 or (len(fs) == 3 and fs[-1] in (1, 3)):
            out.append(path)
    return out


def video_keys(view: EpisodeView) -> list[str]:
    fn = getattr(view.episode, "video_keys", None)
    return [p for p in (fn() if fn is not None else []) if p in view.episode.arrays]


@dataclass
class VideoState:
    times: np.ndarray | None = None  # frame presentation times in the episode (seconds)
    error: str | None = None  # why the container could not be indexed


def _video(view: EpisodeView, path: str) -> VideoState:
    cache = _SCANS.setdefault(view, {})
    key = ("video", path)
    if key not in cache:
        from democli.formats.video import VideoError

        try:
            cache[key] = VideoState(times=view.episode.frame_times(path))
        except VideoError as exc:
            cache[key] = VideoState(error=str(exc))
    return cache[key]


@dataclass
class Scan:
    """What the decoded frames of one camera showed."""

    indices: np.ndarray  # which frames were decoded (every one with --deep)
    mean: np.ndarray  # luminance mean per decoded frame, 0-255
    spread: np.ndarray  # luminance standard deviation per decoded frame
    change: np.ndarray | None  # --deep: mean absolute luminance change from the first frame of the
    # still run it extends (inf where a new picture starts)
    error: str | None = None  # decoding stopped here: C101
    error_frame: int | None = None
    digests: list[str] | None = None  # --deep video: a digest per decoded frame (its luminance sample), for V202


def _luma(frames: np.ndarray, step: int = LUMA_STEP) -> np.ndarray:
    import numpy as np

    small = np.asarray(frames)[:, ::step, ::step]
    if small.ndim == 4 and small.shape[-1] == 3:
        return small @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    return small.reshape(small.shape[:3]).astype(np.float32, copy=False)


def _batches(view: EpisodeView, path: str, starts: list[int], n: int):
    """(first frame, frames, subsampling step) batches to measure; a read that fails ends the
    batches with (the frame it failed at, the exception, 0). A video with --deep is decoded in one
    pass, each frame reduced to the luminance of every LUMA_STEP-th pixel and row read from the
    decoded Y plane (no colour conversion, no scaler, no full-size frame held), as the default
    level's sample is: the luminance of its frames at ``starts`` (keyframes, see ``scan``) in one
    opening of the file; otherwise the reader's slices (sampled frames, or HDF5 batches
    subsampled by ``_luma``)."""
    import numpy as np

    if view.deep and path in video_keys(view):
        from democli.formats.video import decode

        batch, first = [], 0
        try:
            file, index, (t0, t1) = view.episode.video_segment(path)
            seg, stop = index.segment(t0, t1)
            times = index.times[seg:stop]
            frames = (
                decode(file, float(times[0]), float(times[-1]) + index.frame_s, luma_step=LUMA_STEP)
                if len(times)
                else iter(())
            )
            for _t, frame in frames:
                batch.append(frame)
                if len(batch) == BATCH:
                    yield first, np.stack(batch), 1
                    first, batch = first + BATCH, []
                if first + len(batch) >= n:
                    break
        except MemoryError:
            raise
        except Exception as exc:  # a corrupt packet: C101
            yield first + len(batch), exc, 0
            return
        if batch:
            yield first, np.stack(batch), 1
        if first + len(batch) < n:
            yield (
                first + len(batch),
                ValueError(f"decoded {first + len(batch)} of the {n} frames the video's index lists"),
                0,
            )
        return
    if not starts:
        return
    if path in video_keys(view):  # the sample: one container opened, keyframes, luminance of the Y plane
        from democli.formats.video import decode_at

        file, index, (t0, t1) = view.episode.video_segment(path)
        first, _stop = index.segment(t0, t1)
        wanted = index.times[first + np.asarray(starts, dtype=int)]
        done = 0
        try:
            for _t, frame in decode_at(file, wanted, luma_step=LUMA_STEP, frame_s=index.frame_s):
                yield starts[done], frame[None], 1
                done += 1
        except MemoryError:
            raise
        except Exception as exc:  # a corrupt packet: C101
            yield starts[min(done, len(starts) - 1)], exc, 0
        return
    for s in starts:
        stop = min(n, s + BATCH) if view.deep else s + 1
        try:
            frames = view.episode.read_slice(path, s, stop)
        except MemoryError:
            raise
        except Exception as exc:  # a corrupt packet or chunk: C101 (video) / F105 (HDF5)
            yield s, exc, 0
            return
        yield s, frames, LUMA_STEP


def scan(view: EpisodeView, path: str) -> Scan:
    """Decode a camera once per episode for every C2xx rule (and C101's decoding half)."""
    import numpy as np

    cache = _SCANS.setdefault(view, {})
    key = ("scan", path)
    if key in cache:
        return cache[key]
    n = view.episode.arrays[path].frames
    if path in video_keys(view):  # frames the video does not hold are C103's, an unreadable index C101's
        times = _video(view, path).times
        n = 0 if times is None else min(n, len(times))
    if view.deep:
        starts = list(range(0, n, BATCH))
        indices = np.arange(n)
    elif n and path in video_keys(view):
        from democli.formats.video import keyframe_picks

        _file, index, (t0, t1) = view.episode.video_segment(path)
        first, _stop = index.segment(t0, t1)
        indices = keyframe_picks(index, first, first + n, SAMPLE_FRAMES)
        starts = [int(i) for i in indices]
    else:
        indices = np.unique(np.linspace(0, n - 1, min(n, SAMPLE_FRAMES)).round().astype(int)) if n else np.arange(0)
        starts = [int(i) for i in indices]
    means, spreads, changes, done = [], [], [], []
    same = threshold(view, "frozen_diff")
    error = error_frame = None
    prev = None
    digests: list[str] | None = [] if view.deep and path in video_keys(view) else None
    for s, frames, step in _batches(view, path, starts, n):
        if isinstance(frames, BaseException):
            error, error_frame = f"{type(frames).__name__}: {frames}", s
            break
        if digests is not None:
            import xxhash  # a digest per frame, compared for equality only (V202): the fast one

            digests.extend(f"{xxhash.xxh3_64_intdigest(np.ascontiguousarray(f)):016x}" for f in frames)
        luma = _luma(frames, step)
        means.append(luma.mean(axis=(1, 2)))
        spreads.append(luma.std(axis=(1, 2)))
        done.append(np.arange(s, s + len(luma)))
        if view.deep:  # each frame against the first frame of the still run it may extend
            for frame in luma:
                d = np.inf if prev is None else float(np.abs(frame - prev).mean())
                if d >= same:
                    prev = frame
                changes.append(d)

    def cat(xs: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(xs) if xs else np.zeros(0)

    result = Scan(
        cat(done).astype(int),
        cat(means),
        cat(spreads),
        np.asarray(changes) if view.deep else None,
        error,
        error_frame,
        digests,
    )
    cache[key] = result
    return result


@rule("C101", "camera.video_undecodable", "error")
def video_undecodable(view: EpisodeView):
    """A camera's video cannot be opened, indexed or decoded: a file that is not a video, a codec
    this PyAV build cannot decode, a truncated or corrupt stream.

    The index is read for every episode (no decoding); frames are decoded on a sample by
    default and all of them with ``--deep``, so corrupt packets between samples surface only
    with ``--deep``. Training would stop at the first such frame.
    Bad: an MP4 cut off mid-packet. Good: every frame of the segment decodes.
    """
    for path in video_keys(view):
        state = _video(view, path)
        if state.error is not None:
            yield Hit(path, f"{path}: {state.error}")
            continue
        s = scan(view, path)
        if s.error is not None:
            yield Hit(
                path, f"{path}: decoding stopped at frame {s.error_frame}: {s.error}", (s.error_frame, s.error_frame)
            )


@rule("C102", "camera.frame_time_tolerance", "warning")
def frame_time_tolerance(view: EpisodeView):
    """A row's timestamp has no video frame within ``quality.cameras.video_tolerance_s``
    (1e-4 s, lerobot's ``tolerance_s`` default): the check lerobot runs when it decodes.

    What is implemented, precisely: for each row ``i`` with parquet ``timestamp[i]`` that has a
    video frame (rows past the video's frame count are C103's), the nearest presentation time
    ``p`` among this episode's frames (container index, relative to the episode's
    ``from_timestamp`` in a v3.0 file) must satisfy ``|p - timestamp[i]| < tolerance``; lerobot
    queries ``from_timestamp + timestamp[i]`` and raises ``FrameTimestampError`` when the
    nearest decoded frame is further. Its load-time check of the parquet clock (steps of 1/fps
    within tolerance) is not repeated here: gaps and jitter are the T rules'. One finding per
    run of rows. A warning, not an error: the export writes its own clock (resampled by clean).
    Bad: capture times (0.031, 0.117, ...) over frames presented at 0.0, 0.1, ...
    """
    import numpy as np

    tol = threshold(view, "video_tolerance_s")
    ts = view.timestamps
    if ts is None:
        return
    for path in video_keys(view):
        state = _video(view, path)
        if state.times is None or not len(state.times):
            continue
        times = state.times
        rows = min(len(ts), len(times))
        q = ts[:rows]
        pos = np.clip(np.searchsorted(times, q), 1, len(times) - 1) if len(times) > 1 else np.zeros(rows, int)
        near = np.minimum(np.abs(times[pos] - q), np.abs(times[np.maximum(pos - 1, 0)] - q))
        bad = ~(near < tol)

        def describe(a: int, b: int, near=near, path=path) -> str:
            return (
                f"{path}: {frames_text(a, b)} have no video frame within {tol:g} s of their timestamp "
                f"(up to {near[a : b + 1].max():.4g} s off); lerobot would raise FrameTimestampError"
            )

        yield from run_hits(path, bad, describe)


@rule("C103", "camera.video_length", "error")
def video_length(view: EpisodeView):
    """A camera's video holds fewer or more frames for the episode than the episode has rows.

    Counted from the container index (no decoding), per camera. When the video is short, the
    finding names the rows past the video's end; those rows cannot be loaded with a frame.
    Bad: 197 rows over a video cut at 150 frames. Good: one frame per row.
    """
    n = view.frames
    if n is None:
        return
    for path in video_keys(view):
        state = _video(view, path)
        if state.times is None:
            continue
        have = len(state.times)
        if have < n:
            end = f"{state.times[-1]:.3f} s" if have else "its start"
            yield Hit(
                path,
                f"{path}: the video holds {have} frames for this episode's {n} rows; rows "
                f"{have}-{n - 1} lie past the video's end ({end})",
                (have, n - 1),
            )
        elif have > n:
            yield Hit(path, f"{path}: the video holds {have} frames for this episode's {n} rows ({have - n} more)")


def _moving(view: EpisodeView, a: int, b: int) -> bool:
    """Whether some state or action dimension moves over frames a..b by more than
    ``MOVING_FRACTION`` of its range over the episode."""
    import numpy as np

    for path, _spec in view.value_keys():
        v = view.values(path)
        if v is None or not len(v):
            continue
        span = np.nanmax(v, axis=0) - np.nanmin(v, axis=0)
        run = v[a : b + 1]
        moved = np.nanmax(run, axis=0) - np.nanmin(run, axis=0)
        if np.any((span > 0) & (moved > MOVING_FRACTION * span)):
            return True
    return False


@rule("C201", "camera.frozen", "warning", pixels=True)
def frozen(view: EpisodeView):
    """A camera shows the same picture for longer than ``quality.cameras.max_frozen_s`` (1 s)
    while the state or the action moves: a frozen driver or a dropped stream re-sending its
    last frame. ``--deep`` only (it needs every frame).

    A run is frames whose mean absolute luminance difference from the run's first frame stays
    below ``quality.cameras.frozen_diff`` (1.0 of 255, on a 4× subsampled image; measured
    against the first frame, not the previous one, so a slow drift does not pass for still and
    a lossy encoder's noise on a repeated frame does not break the run); moving means a state
    or action dimension travels over 5% of its range in the episode during the run, so an idle
    robot in a still scene is not frozen. One finding per run, with its frame range. A camera
    that is one constant picture throughout (no sensor noise: an unused slot) is V202's.
    """
    import numpy as np

    limit = threshold(view, "max_frozen_s") * view.contract.control_hz
    same = threshold(view, "frozen_diff")
    for path in cameras(view):
        s = scan(view, path)
        if s.change is None or not len(s.change) or _placeholder(s):
            continue
        mask = np.zeros(view.episode.arrays[path].frames, dtype=bool)
        mask[s.indices] = s.change < same
        runs = [(a - 1, b) for a, b in _runs(mask) if b - a + 2 > limit and _moving(view, a - 1, b)]
        keep = np.zeros_like(mask)
        for a, b in runs:
            keep[a : b + 1] = True
        yield from run_hits(
            path,
            keep,
            lambda a, b, path=path: (
                f"{path}: {frames_text(a, b)} show one picture for {(b - a + 1) / view.contract.control_hz:.3g} s "
                f"while the robot moves (camera frozen)"
            ),
        )


def _runs(mask):
    from democli.checks.base import runs

    return runs(mask)


def _placeholder(s: Scan) -> bool:
    """One constant picture in every decoded frame: an unused camera slot (zeros, a fixed
    value), which V202 names once for the dataset; a real camera, even capped, shows noise."""
    return bool(len(s.mean)) and not s.spread.any() and bool((s.mean == s.mean[0]).all())


def _bad_frames(view: EpisodeView, path: str, bad_of) -> np.ndarray:
    import numpy as np

    s = scan(view, path)
    mask = np.zeros(view.episode.arrays[path].frames, dtype=bool)
    if len(s.indices):
        mask[s.indices] = bad_of(s)
    return mask


@rule("C202", "camera.blank_frames", "warning")
def blank_frames(view: EpisodeView):
    """Black or blank camera frames: mean luminance below ``quality.cameras.black_luma`` (16 of
    255) or a luminance spread (standard deviation) below ``quality.cameras.blank_spread`` (2):
    a lens cap, a camera that lost its stream, a frame of one colour (a white one is C203's).

    Checked on a sample of frames by default, on every frame with ``--deep``; one finding per run.
    An episode whose every decoded frame is one constant picture (an unused camera slot filled
    with zeros) is left to V202: a real camera, even capped, shows sensor noise.
    """
    black, flat, high = (
        threshold(view, "black_luma"),
        threshold(view, "blank_spread"),
        threshold(view, "saturated_luma"),
    )
    for path in cameras(view):
        s = scan(view, path)
        if _placeholder(s):
            continue
        mask = _bad_frames(view, path, lambda s: (s.mean < black) | ((s.spread < flat) & (s.mean <= high)))
        yield from run_hits(
            path,
            mask,
            lambda a, b, path=path, s=s: (
                f"{path}: {frames_text(a, b)} are black or blank (luminance mean "
                f"{s.mean[(s.indices >= a) & (s.indices <= b)].min():.3g}, spread "
                f"{s.spread[(s.indices >= a) & (s.indices <= b)].min():.3g})"
            ),
        )


@rule("C203", "camera.saturated_frames", "warning")
def saturated_frames(view: EpisodeView):
    """Blown-out camera frames: mean luminance above ``quality.cameras.saturated_luma`` (245 of
    255), an exposure that ran away or a light pointed into the lens.

    Checked on a sample of frames by default, on every frame with ``--deep``; one finding per run.
    """
    high = threshold(view, "saturated_luma")
    for path in cameras(view):
        mask = _bad_frames(view, path, lambda s: s.mean > high)
        yield from run_hits(
            path,
            mask,
            lambda a, b, path=path: f"{path}: {frames_text(a, b)} are saturated (mean luminance over {high:g})",
        )


def capture_times(view: EpisodeView) -> dict[str, np.ndarray]:
    """Camera key -> its per-frame capture times (``/observation_timestamps/<key>``), float64,
    for every camera that carries them over the episode's length."""
    import numpy as np

    out = {}
    for path in cameras(view):
        cap_path = "observation_timestamps/" + path.split("/", 1)[1]
        info = view.episode.arrays.get(cap_path)
        if info is None or info.frame_shape != () or not view.length_ok(cap_path):
            continue
        cap = view.read(cap_path)
        if cap is not None and cap.dtype.kind in "fi":
            out[path] = cap.astype(np.float64, copy=False)
    return out


@rule("C301", "camera.camera_skew", "warning")
def camera_skew(view: EpisodeView):
    """Two cameras captured the same control frame further apart than
    ``quality.cameras.max_camera_skew_ms`` (unset: ``timestamps.max_sync_skew_ms``, 15 ms), each
    camera still within that limit of its own control tick.

    A multi-view policy sees the wrist and the external view of different moments; a camera
    that is itself off its tick is T105's (one fault, one finding), so C301 judges only the
    frames where both cameras of a pair pass T105 and still disagree — two cameras each a
    little late in opposite directions. Needs per-frame capture times
    (``/observation_timestamps/<key>`` of two or more cameras); a LeRobot video's presentation
    times are checked against the parquet clock by C102 instead. One finding per pair of
    cameras and run of frames, keyed by the pair's first camera.
    Bad: wrist captured 12 ms after its tick and external 12 ms before it over frames 50-80
    (24 ms apart). Good: both within a few ms of each other.
    """
    import numpy as np

    ts = view.timestamps
    caps = capture_times(view)
    if ts is None or len(caps) < 2:
        return
    own = view.contract.camera_quality.get("max_camera_skew_ms")
    limit = (view.contract.max_sync_skew_ms if own is None else float(own)) / 1000.0
    tick = view.contract.max_sync_skew_ms / 1000.0
    names = sorted(caps)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            apart = np.abs(caps[a] - caps[b])
            with np.errstate(invalid="ignore"):
                on_tick = (np.abs(caps[a] - ts) <= tick) & (np.abs(caps[b] - ts) <= tick)
                bad = on_tick & (apart > limit)

            def describe(x: int, y: int, a=a, b=b, apart=apart) -> str:
                worst = float(np.nanmax(apart[x : y + 1])) * 1000
                return (
                    f"{a.split('/', 1)[1]} and {b.split('/', 1)[1]} were captured up to {worst:.1f} ms apart "
                    f"at {frames_text(x, y)} (limit {limit * 1000:g} ms)"
                )

            yield from run_hits(a, bad, describe)
