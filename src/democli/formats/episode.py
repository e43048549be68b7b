"""The episode interface every reader presents: lazy arrays by dataset path, plus metadata.

A dataset path names one array the way the canonical layout stores it: ``timestamps``,
``observations/<key>``, ``actions/<key>``, ``observation_timestamps/<key>``,
``raw/<stream>/data``, ``raw/<stream>/timestamps``, and ``steps/<signal>`` for the per-step
signals of a learning layout that are neither observation nor action: ``steps/reward``,
``steps/done`` and ``steps/success`` (robomimic's ``rewards``/``dones``, LeRobot's
``next.reward``/``next.done``/``next.success``, RLDS's ``reward``/``is_terminal``). Checks speak
only in these paths, so a reader for another layout only has to map its arrays onto them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterator

if TYPE_CHECKING:  # numpy is imported where arrays are read: `democli --help` and the rules list stay light
    import numpy as np

STEPS = "steps"
# A layout's name for a per-step signal (its last path part, LeRobot's ``next.`` dropped) -> the signal.
_STEP_SIGNALS = {
    "reward": "reward",
    "rewards": "reward",
    "done": "done",
    "dones": "done",
    "is_terminal": "done",
    "success": "success",
    "successes": "success",
}


def step_signal(native: str) -> str | None:
    """``steps/<signal>`` for a layout's per-step reward, done or success array, else None."""
    name = native.rsplit("/", 1)[-1]
    if name.startswith("next."):
        name = name[len("next.") :]
    signal = _STEP_SIGNALS.get(name)
    return None if signal is None else f"{STEPS}/{signal}"


@dataclass(frozen=True)
class EpisodeRef:
    """What a worker needs to open one episode: picklable, small, no open handles."""

    id: str
    path: str  # relative to the input root, POSIX separators
    locator: str | None = None
    format: str = "canonical"


@dataclass(frozen=True)
class ArrayInfo:
    shape: tuple[int, ...]
    dtype: str
    chunks: tuple[int, ...] | None = None
    compression: str | None = None

    @property
    def frames(self) -> int:
        return self.shape[0] if self.shape else 0

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return self.shape[1:]


@dataclass(frozen=True)
class Blocked:
    """An entry the reader refused to follow, and why (links out, external storage, filters)."""

    path: str
    reason: str  # "external" | "filter"
    message: str


@dataclass
class Episode:
    """Base of an opened episode. Readers fill ``arrays`` and ``blocked`` and implement ``read``."""

    ref: EpisodeRef
    arrays: dict[str, ArrayInfo] = field(default_factory=dict)
    blocked: dict[str, Blocked] = field(default_factory=dict)
    metadata_raw: str | None = None
    metadata_error: str | None = None  # set when the metadata exists but is not text
    # An episode inside a multi-episode file: its bytes on disk (the manifest's ``bytes``: its
    # share of the files it is read from, docs/formats.md). None: the reader does not know it.
    stored_bytes: int | None = None
    # The episode's own group is a link out of the file (an HDF5 external link): nothing of it is
    # read, its one finding is F103 naming the link (checks.run_rules runs no other rule on it).
    blocked_whole: bool = False

    @property
    def id(self) -> str:
        return self.ref.id

    def paths(self, group: str) -> list[str]:
        prefix = group + "/"
        return sorted(p for p in self.arrays if p.startswith(prefix) and "/" not in p[len(prefix) :])

    def raw_streams(self) -> list[str]:
        names = set()
        for p in self.arrays:
            parts = p.split("/")
            if len(parts) == 3 and parts[0] == "raw":
                names.add(parts[1])
        return sorted(names)

    def read(self, path: str) -> np.ndarray:
        raise NotImplementedError

    def iter_frames(self, path: str, batch: int = 16) -> Iterator[np.ndarray]:
        """Read a large array a few frames at a time so memory stays bounded."""
        n = self.arrays[path].frames
        for start in range(0, n, batch):
            yield self.read_slice(path, start, min(n, start + batch))

    def read_slice(self, path: str, start: int, stop: int) -> np.ndarray:
        return self.read(path)[start:stop]

    def read_frames(self, path: str, indices) -> np.ndarray:
        """The frames at ``indices`` (sorted), stacked: a few frames of a camera without reading
        the whole array (a video reader decodes them in one opening of its file)."""
        import numpy as np

        return np.stack([self.read_slice(path, int(i), int(i) + 1)[0] for i in indices])

    def close(self) -> None:
        pass

    def __enter__(self) -> "Episode":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
