"""Where a LeRobot dataset keeps its files: the path templates LeRobot writes (v3.0 and v2.1),
the fields a template may use, the dataset root a data file belongs to, and the error for a
file reached through a symbolic link out of the folder. The LeRobot exporter writes with the
same templates the reader checks.
"""

from __future__ import annotations

from pathlib import Path

from democli.safepath import UnsafePath

# The templates LeRobot's own writer puts in meta/info.json (``data_path``, ``video_path``).
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
DATA_PATH_V21 = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH_V21 = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
# The fields a template may use (with a sample value each, to format it once before it is trusted).
TEMPLATE_FIELDS = {
    "data_path": {"chunk_index": 0, "file_index": 0, "episode_chunk": 0, "episode_index": 0},
    "video_path": {"chunk_index": 0, "file_index": 0, "episode_chunk": 0, "episode_index": 0, "video_key": "k"},
}


def dataset_root(root: Path, rel: str) -> Path:
    """The LeRobot root a data file belongs to: the nearest folder above it with meta/info.json."""
    here = (root / rel).parent
    key = (str(root), str(here))
    hit = _ROOTS.get(key)  # thousands of episodes share a few data folders: one stat, not a walk
    if hit is not None and (hit / "meta" / "info.json").is_file():
        return hit
    if len(_ROOTS) > 1024:
        _ROOTS.clear()
    _ROOTS[key] = _find_root(root, here)
    return _ROOTS[key]


_ROOTS: dict[tuple[str, str], Path] = {}


def _find_root(root: Path, here: Path) -> Path:
    for folder in [here, *here.parents]:
        if (folder / "meta" / "info.json").is_file():
            return folder
        if folder == root or root not in folder.parents:
            break
    return root


class LinkOut(UnsafePath):
    """An episode's data or video file is a symbolic link leading outside the dataset folder: the
    listing leaves the episode out as F108 (``rel`` names the file); anywhere else it is exit 2."""

    def __init__(self, rel: str, root: Path):
        super().__init__(
            f"{rel} is a symbolic link to a file outside {root}; not followed",
            hint="put the file itself in the dataset folder",
        )
        self.rel = rel
