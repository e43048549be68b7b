"""What a rule sees of one episode: its arrays read once and shared, and the contract.

Value rules only ever see arrays that are present, not blocked, of the episode's length and
of the contract's frame shape: a structural fault is reported once, by its own rule, and
does not cascade into value findings on the same key.
"""

from __future__ import annotations

import json
from collections import Counter
from functools import cached_property
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # numpy and the readers load with the first episode, not with `democli rules`
    import numpy as np

    from democli.contract import Contract, KeySpec
    from democli.formats.episode import Episode

LENGTH_GROUPS = ("observations", "actions", "observation_timestamps")


def max_grid_points(frames: int) -> int:
    """The most points the uniform smoothing grid of ``frames`` frames may have."""
    return 16 * frames + 100_000


class EpisodeView:
    def __init__(self, episode: Episode, contract: Contract, deep: bool = False):
        self.episode = episode
        self.contract = contract
        self.deep = deep
        self.read_errors: dict[str, str] = {}
        self._cache: dict[str, np.ndarray | None] = {}
        self._values: dict[str, np.ndarray | None] = {}
        self._on_grid: dict[tuple, np.ndarray] = {}
        self._value_keys: list[tuple[str, KeySpec | None]] | None = None
        self.memo: dict[str, object] = {}  # what several rules derive alike, computed once per episode

    @property
    def id(self) -> str:
        return self.episode.id

    @property
    def period(self) -> float:
        return 1.0 / self.contract.control_hz

    def spec(self, path: str) -> KeySpec | None:
        return self.contract.keys.get(path)

    def is_image(self, path: str) -> bool:
        spec = self.spec(path)
        if spec is not None:
            return spec.is_image
        info = self.episode.arrays.get(path)
        return info is not None and len(info.frame_shape) >= 2 and info.dtype in ("uint8", "uint16")

    def read(self, path: str) -> np.ndarray | None:
        """The whole array, or None when it is absent or failed to read (recorded for F105)."""
        import numpy as np

        if path in self._cache:
            return self._cache[path]
        value = None
        if path in self.episode.arrays and path not in self.read_errors:
            try:
                value = np.asarray(self.episode.read(path))
            except MemoryError:
                raise
            except Exception as exc:  # a corrupt chunk, a decompression error: F105's business
                self.read_errors[path] = f"{type(exc).__name__}: {exc}"
            clock = path.rsplit("/", 1)[-1] == "timestamps" or path.startswith("observation_timestamps/")
            if value is not None and clock and value.dtype.kind not in "iuf":
                # a clock of object references or strings (a damaged or foreign file) reads as no clock
                self.read_errors[path] = f"its dtype {value.dtype} is not a number"
                value = None
        self._cache[path] = value
        return value

    @cached_property
    def frames(self) -> int | None:
        """The episode's length: the timestamps', else the most common length of its keys."""
        ts = self.episode.arrays.get("timestamps")
        if ts is not None and len(ts.shape) == 1:
            return ts.shape[0]
        lengths = [
            info.frames
            for path, info in self.episode.arrays.items()
            if path.split("/", 1)[0] in ("observations", "actions") and info.shape
        ]
        if not lengths:
            return None
        return Counter(lengths).most_common(1)[0][0]

    def length_ok(self, path: str) -> bool:
        info = self.episode.arrays.get(path)
        return info is not None and bool(info.shape) and info.frames == self.frames

    def usable(self, path: str) -> bool:
        info = self.episode.arrays.get(path)
        if info is None or not self.length_ok(path):
            return False
        spec = self.spec(path)
        return spec is None or tuple(info.frame_shape) == tuple(spec.shape)

    def values(self, path: str) -> np.ndarray | None:
        """A usable key as a (T, D) float64 array (or None), for value rules: converted once and
        shared, so a rule must not write into it."""
        import numpy as np

        if path in self._values:
            return self._values[path]
        value = None
        if self.usable(path) and not self.is_image(path):
            arr = self.read(path)
            if arr is not None and arr.dtype.kind in "fiub":
                value = arr.reshape(arr.shape[0], -1).astype(np.float64, copy=False)
                value.flags.writeable = False
        self._values[path] = value
        return value

    def value_keys(self) -> list[tuple[str, KeySpec | None]]:
        """Non-image observation and action keys in the file, with their contract spec if any:
        found once per episode (a dozen rules ask). Shared: not to be changed."""
        if self._value_keys is None:
            out = []
            for group in ("observations", "actions"):
                for path in self.episode.paths(group):
                    if not self.is_image(path):
                        out.append((path, self.spec(path)))
            self._value_keys = out
        return self._value_keys

    @cached_property
    def timestamps(self) -> np.ndarray | None:
        import numpy as np

        if "timestamps" not in self.episode.arrays or self.episode.arrays["timestamps"].frame_shape != ():
            return None
        ts = self.read("timestamps")
        return None if ts is None or ts.dtype.kind not in "fi" else ts.astype(np.float64, copy=False)

    @cached_property
    def clean_timestamps(self) -> np.ndarray | None:
        """Timestamps fit for derivatives: finite and strictly increasing, at least 2, and with
        gaps the smoothing grid can span (``max_grid_points``): a clock whose gaps hold millions
        of its median steps (a pause of hours in a 30 Hz episode, or a garbled value) is left to
        the timing rules that report the gap."""
        import numpy as np

        from democli.checks.smoothing import finite_median

        ts = self.timestamps
        if ts is None or len(ts) < 2 or not np.isfinite(ts).all():
            return None
        steps = np.diff(ts)
        if not (steps > 0).all() or (ts[-1] - ts[0]) / finite_median(steps) > max_grid_points(len(ts)):
            return None
        return ts

    @cached_property
    def grid(self):
        """The uniform smoothing grid of the clean timestamps (shared by jerk and idle rules)."""
        from democli.checks.smoothing import uniform_grid

        return uniform_grid(self.clean_timestamps) if self.clean_timestamps is not None else None

    def on_grid(self, path: str, x: np.ndarray) -> np.ndarray | None:
        """``x`` (a position of ``path``, from ``positions``) linearly resampled onto ``grid``:
        computed once for the jerk and the idle rules. None without a grid. Shared: not to be
        written into."""
        if self.grid is None:
            return None
        # The same slice of the same shared (read-only) values array: two quality.position
        # entries on one key with other dimensions are two slices, two resamplings.
        key = (path, x.__array_interface__["data"][0], x.shape, x.strides)
        if key not in self._on_grid:
            from democli.checks.smoothing import resample

            xs = resample(self.clean_timestamps, x, self.grid[0])
            xs.flags.writeable = False
            self._on_grid[key] = xs
        return self._on_grid[key]

    @cached_property
    def metadata(self) -> tuple[dict | None, str | None]:
        """(metadata, None) or (None, the reason it is unusable)."""
        ep = self.episode
        if ep.metadata_error:
            return None, ep.metadata_error
        if ep.metadata_raw is None:
            return None, "no metadata attribute on the file's root"
        from democli.formats.canonical import parse_metadata

        try:
            return parse_metadata(ep.metadata_raw), None
        except (ValueError, json.JSONDecodeError) as exc:
            return None, f"metadata is not valid JSON: {exc}"

    def positions(self) -> list[tuple[str, np.ndarray]]:
        """End-effector positions named by the contract's quality.position, (T, 2|3) each."""
        out = []
        for ref in self.contract.positions:
            arr = self.values(f"observations/{ref.key}")
            if arr is not None:
                out.append((f"observations/{ref.key}", arr[:, ref.start : ref.stop]))
        return out
