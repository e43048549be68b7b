"""Recognise the layout of an input, so an unsupported one gets a clear name, not a crash."""

from __future__ import annotations

import json
from pathlib import Path

HDF5_SUFFIXES = (".h5", ".hdf5", ".hdf")
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
SAMPLE_FILES = 5


def is_hdf5_name(path: Path) -> bool:
    return path.suffix.lower() in HDF5_SUFFIXES


def classify_hdf5(path: Path) -> str:
    """Name the layout of one HDF5 file: canonical, grouped, robomimic, robosuite-raw, aloha,
    actions-dataset (the seeds' variant), unknown, or unreadable."""
    from democli.formats.canonical import _h5py, looks_canonical

    h5py = _h5py()
    try:
        with h5py.File(path, "r") as f:
            keys = set(f.keys())
            if "data" in keys and isinstance(f.get("data", getlink=True), h5py.HardLink) \
                    and isinstance(f["data"], h5py.Group):
                demos = sorted(k for k in f["data"].keys() if k.startswith("demo"))
                if demos:
                    first = f["data"][demos[0]]
                    if isinstance(first, h5py.Group) and "obs" in first:
                        return "robomimic"
                    return "robosuite-raw"
            if any(k.startswith("episode_") for k in keys) and "timestamps" not in keys:
                return "grouped"
            if "observations" in keys and "action" in keys:
                obs = f["observations"]
                if isinstance(obs, h5py.Group) and "qpos" in obs:
                    return "aloha"
            if "actions" in keys and isinstance(f.get("actions", getlink=True), h5py.HardLink) \
                    and isinstance(f["actions"], h5py.Dataset):
                return "actions-dataset"
            if looks_canonical(f):
                return "canonical"
            return "unknown"
    except OSError:
        return "unreadable"


DESCRIPTIONS = {
    "grouped": "an HDF5 file holding many episodes as /episode_NNNNNN groups",
    "robomimic": "a robomimic HDF5 file (/data/demo_N/obs)",
    "robosuite-raw": ("a robosuite raw demonstration file (/data/demo_N with states and actions but no obs/ "
                      "group): not robomimic's layout. Convert it with robomimic's dataset_states_to_obs.py "
                      "first"),
    "aloha": "an ACT/ALOHA episode file (/observations/qpos, /action)",
    "actions-dataset": "an HDF5 episode with /actions as one dataset (not one dataset per action key)",
}


def _lerobot(path: Path) -> str | None:
    info = path / "meta" / "info.json"
    if not info.is_file():
        return None
    try:
        version = json.loads(info.read_text(encoding="utf-8")).get("codebase_version", "unknown")
    except (OSError, ValueError, AttributeError):
        version = "unknown"
    return f"a LeRobot dataset (codebase_version {version}, meta/info.json)"


def _rlds(path: Path) -> str | None:
    for depth in range(3):
        pattern = "/".join(["*"] * depth + ["dataset_info.json"]) if depth else "dataset_info.json"
        for hit in sorted(path.glob(pattern)):
            if (hit.parent / "features.json").is_file() or any(hit.parent.glob("*.tfrecord*")):
                rel = hit.parent.relative_to(path).as_posix() if hit.parent != path else "."
                return f"an RLDS/TFDS dataset ({rel}: dataset_info.json and tfrecord shards)"
    return None


def describe_foreign(path: Path, hdf5_files: list[Path]) -> str | None:
    """Return a description of a layout democli cannot read yet, or None when it can."""
    if path.is_dir():
        for probe in (_lerobot, _rlds):
            found = probe(path)
            if found:
                return found
    seen_canonical = False
    foreign: str | None = None
    for f in hdf5_files[:SAMPLE_FILES]:
        kind = classify_hdf5(f)
        if kind == "canonical":
            seen_canonical = True
        elif kind in DESCRIPTIONS and foreign is None:
            rel = f.name if path.is_file() else f.relative_to(path).as_posix()
            foreign = f"{DESCRIPTIONS[kind]} ({rel})"
    if foreign and not seen_canonical:
        return foreign
    return None
