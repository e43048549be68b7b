"""Recognise the layout of an input, so an unsupported one gets a clear name, not a crash."""

from __future__ import annotations

import os
import re
from pathlib import Path

from democli.safepath import h5_open, is_inside

HDF5_SUFFIXES = (".h5", ".hdf5", ".hdf")
SAMPLE_FILES = 5
TREE_ENTRIES = 12  # groups and datasets shown when describing a layout democli does not know


def is_hdf5_name(path: Path) -> bool:
    return path.suffix.lower() in HDF5_SUFFIXES


def classify_hdf5(path: Path) -> str:
    """Name the layout of one HDF5 file: canonical, grouped, robomimic, robosuite-raw,
    legacy-robosuite, aloha, actions-dataset (the seeds' variant), unknown, or unreadable."""
    from democli.formats.canonical import _h5py, looks_canonical

    h5py = _h5py()
    try:
        with h5_open(h5py, path) as f:
            keys = set(f.keys())
            if (
                "data" in keys
                and isinstance(f.get("data", getlink=True), h5py.HardLink)
                and isinstance(f["data"], h5py.Group)
            ):
                demos = sorted(k for k in f["data"].keys() if k.startswith("demo"))
                if demos:
                    from democli.formats.grouped import hard_child

                    first = hard_child(h5py, f["data"], demos[0])  # never an external link's file
                    if isinstance(first, h5py.Group) and "obs" in first:
                        return "robomimic"
                    if isinstance(first, h5py.Group) and "actions" not in first:
                        return "legacy-robosuite"
                    return "robosuite-raw"
            if any(k.startswith("episode_") for k in keys) and "timestamps" not in keys:
                return "grouped"
            if "observations" in keys and "action" in keys:
                from democli.formats.grouped import hard_child

                obs = hard_child(h5py, f, "observations")
                if isinstance(obs, h5py.Group) and "qpos" in obs:
                    return "aloha"
            if (
                "actions" in keys
                and isinstance(f.get("actions", getlink=True), h5py.HardLink)
                and isinstance(f["actions"], h5py.Dataset)
            ):
                return "actions-dataset"
            if not keys or (looks_canonical(f) and _canonical_shape(h5py, f)):
                return "canonical"
            entries = keys & {"timestamps", "observations", "actions"}
            if entries and not any(isinstance(f.get(k, getlink=True), h5py.HardLink) for k in entries):
                return "canonical"  # the canonical entries, but as links: where they lead is F103's to report
            return "unknown"
    except Exception:  # a damaged file is the canonical reader's to report (F101), never a crash here
        return "unreadable"


def _canonical_shape(h5py, f) -> bool:
    """The canonical layout's own entries: /timestamps, or an entry directly under /observations or
    /actions (links included: where they point is F103's). A file whose /observations holds only
    groups is not canonical; an empty file is (F102 reports it)."""
    if not len(f) or "timestamps" in f:
        return True
    for group in ("observations", "actions"):
        g = f.get(group) if isinstance(f.get(group, getlink=True), h5py.HardLink) else None
        if isinstance(g, h5py.Group):
            for key in g:
                link = g.get(key, getlink=True)
                if not isinstance(link, h5py.HardLink) or not isinstance(g[key], h5py.Group):
                    return True
    return False


def describe_tree(path: Path, limit: int = TREE_ENTRIES) -> str:
    """What an HDF5 file holds, briefly: groups and datasets with shape and dtype, numbered
    siblings (demo_0, demo_1, ...) shown once with their count, cut after ``limit`` entries."""
    from democli.formats.canonical import _h5py

    h5py = _h5py()
    shown: list[str] = []
    more = [0]

    def walk(group, prefix: str) -> None:
        seen: dict[str, list[str]] = {}
        for key in sorted(group):
            seen.setdefault(re.sub(r"\d+", "N", key), []).append(key)
        for keys in seen.values():
            key = keys[0]
            name = f"{prefix}{key}"
            link = group.get(key, getlink=True)
            if not isinstance(link, h5py.HardLink):
                entry, obj = f"{name} (link, not followed)", None
            else:
                obj = group[key]
                if isinstance(obj, h5py.Dataset):
                    entry = f"{name} {list(obj.shape)} {obj.dtype}"
                else:
                    entry = f"{name}/"
            if len(keys) > 1:
                entry += f" (and {len(keys) - 1} more like it)"
            if len(shown) >= limit:
                more[0] += 1
                continue
            shown.append(entry)
            if isinstance(obj, h5py.Group):
                walk(obj, name + "/")

    try:
        with h5_open(h5py, path) as f:
            walk(f, "")
    except Exception as exc:  # noqa: BLE001  a damaged file: say so rather than fail to describe it
        return f"nothing readable ({type(exc).__name__})"
    if not shown:
        return "no groups or datasets"
    return ", ".join(shown) + (f", ... ({more[0]} more)" if more[0] else "")


UNKNOWN_HINT = (
    "name where each contract key lives with source: (e.g. source: traj/joint_pos, see "
    "docs/readers.md) and read the file with --input-format canonical, or convert it to a layout "
    "democli reads; --input-format names the readers"
)

DESCRIPTIONS = {
    "robosuite-raw": (
        "a robosuite raw demonstration file (/data/demo_N with states and actions but no obs/ "
        "group): not robomimic's layout. Convert it with robomimic's dataset_states_to_obs.py "
        "first"
    ),
    "legacy-robosuite": (
        "a legacy robosuite 0.x demonstration file (/data/demo_N without actions or obs/): "
        "not robomimic's layout. Replay it with robosuite and convert it with robomimic's "
        "dataset_states_to_obs.py first"
    ),
}


def lerobot_root(path: Path) -> bool:
    """Whether path holds meta/info.json, itself and not through a link that leads out of it."""
    marker = path / "meta" / "info.json"
    return marker.is_file() and is_inside(path, marker)


def _subfolders(top: Path, folder: Path) -> list[Path]:
    """folder's visible subfolders, sorted, leaving out links whose target is outside top: detection
    never looks through a directory link out of the input (docs/security.md)."""
    try:
        entries = sorted(os.scandir(folder), key=lambda e: e.name)
    except OSError:
        return []
    return [
        Path(e.path)
        for e in entries
        if not e.name.startswith(".") and _is_dir(e) and (not e.is_symlink() or is_inside(top, e.path))
    ]


def _is_dir(entry: os.DirEntry) -> bool:
    """entry.is_dir(), False for a link loop (ELOOP: a link to a path through itself), which
    DirEntry raises where Path.is_dir says False; found by fuzz/common.py's planting programs."""
    try:
        return entry.is_dir()
    except OSError:
        return False


def rlds_root(path: Path) -> Path | None:
    """The folder holding dataset_info.json and tfrecord shards: path itself or up to two levels below,
    never reached through a directory link that leads out of path."""
    level = [path]
    for _depth in range(3):
        for folder in level:
            hit = folder / "dataset_info.json"
            if (
                hit.is_file()
                and is_inside(path, hit)
                and ((folder / "features.json").is_file() or any(folder.glob("*.tfrecord*")))
            ):
                return folder
        level = [sub for folder in level for sub in _subfolders(path, folder)]
    return None


def detect_folder(path: Path) -> str | None:
    """The folder layouts: a LeRobot dataset (meta/info.json), an RLDS/TFDS folder or a Diffusion
    Policy zarr v2 replay buffer (the store, or a folder holding one ``*.zarr`` store)."""
    if not path.is_dir():
        return None
    if lerobot_root(path):
        return "lerobot"
    if rlds_root(path) is not None:
        return "rlds"
    from democli.formats.diffusion_policy import store_of

    if store_of(path) is not None:
        return "diffusion-policy"
    return None


def describe_foreign(path: Path, hdf5_files: list[Path]) -> str | None:
    """Describe the first file among hdf5_files whose layout democli cannot read, or None:
    what kind of file it is and what it holds."""
    for f in hdf5_files[:SAMPLE_FILES]:
        kind = classify_hdf5(f)
        if kind in DESCRIPTIONS or kind == "unknown":
            rel = f.name if path.is_file() else f.relative_to(path).as_posix()
            what = DESCRIPTIONS.get(kind, "an HDF5 file in a layout democli does not know (unknown layout)")
            return f"{what} ({rel} holds: {describe_tree(f)})"
    return None


def open_unknown(root: Path, ref):
    """The reader of a file in an unknown layout beside readable ones: opening it says what it holds,
    so validate reports one F101 naming the layout instead of blaming the contract."""
    from democli.errors import InputError

    raise InputError(f"unknown layout: {describe_tree(root / ref.path)}", hint=UNKNOWN_HINT)
