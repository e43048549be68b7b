"""Recognise the layout of an input, so an unsupported one gets a clear name, not a crash."""

from __future__ import annotations

from pathlib import Path

HDF5_SUFFIXES = (".h5", ".hdf5", ".hdf")
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
SAMPLE_FILES = 5


def is_hdf5_name(path: Path) -> bool:
    return path.suffix.lower() in HDF5_SUFFIXES


def classify_hdf5(path: Path) -> str:
    """Name the layout of one HDF5 file: canonical, grouped, robomimic, robosuite-raw,
    legacy-robosuite, aloha, actions-dataset (the seeds' variant), unknown, or unreadable."""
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
                    if isinstance(first, h5py.Group) and "actions" not in first:
                        return "legacy-robosuite"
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
    except Exception:  # a damaged file is the canonical reader's to report (F101), never a crash here
        return "unreadable"


DESCRIPTIONS = {
    "robosuite-raw": ("a robosuite raw demonstration file (/data/demo_N with states and actions but no obs/ "
                      "group): not robomimic's layout. Convert it with robomimic's dataset_states_to_obs.py "
                      "first"),
    "legacy-robosuite": ("a legacy robosuite 0.x demonstration file (/data/demo_N without actions or obs/): "
                         "not robomimic's layout. Replay it with robosuite and convert it with robomimic's "
                         "dataset_states_to_obs.py first"),
}


def lerobot_root(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


def rlds_root(path: Path) -> Path | None:
    """The folder holding dataset_info.json and tfrecord shards: path itself or up to two levels below."""
    for depth in range(3):
        pattern = "/".join(["*"] * depth + ["dataset_info.json"])
        for hit in sorted(path.glob(pattern)):
            if (hit.parent / "features.json").is_file() or any(hit.parent.glob("*.tfrecord*")):
                return hit.parent
    return None


def detect_folder(path: Path) -> str | None:
    """The folder layouts: a LeRobot dataset (meta/info.json) or an RLDS/TFDS folder."""
    if not path.is_dir():
        return None
    if lerobot_root(path):
        return "lerobot"
    if rlds_root(path) is not None:
        return "rlds"
    return None


def describe_foreign(path: Path, hdf5_files: list[Path]) -> str | None:
    """Describe the first file among hdf5_files whose layout democli cannot read, or None."""
    for f in hdf5_files[:SAMPLE_FILES]:
        kind = classify_hdf5(f)
        if kind in DESCRIPTIONS:
            rel = f.name if path.is_file() else f.relative_to(path).as_posix()
            return f"{DESCRIPTIONS[kind]} ({rel})"
    return None
