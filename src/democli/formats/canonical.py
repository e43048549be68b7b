"""Reader for the canonical layout: one HDF5 file per episode (DESIGN §3).

Opening walks the link table without resolving anything: external links, virtual
datasets with sources in other files and external raw storage are recorded as blocked
and never touched, so a file cannot make democli read outside the dataset. Dynamically
loaded filter plugins are switched off before any file is opened: a plugin is code.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from democli.formats.episode import ArrayInfo, Blocked, Episode, EpisodeRef

GROUPS = ("observations", "actions", "observation_timestamps", "raw")


def _h5py():
    """h5py with dynamically loaded filter plugins disabled, in whichever process opens files.

    HDF5 reads HDF5_PLUGIN_PRELOAD when the library starts ("::" disables plugin loading),
    and the search path list is emptied as well, in case h5py was imported earlier.
    """
    os.environ.setdefault("HDF5_PLUGIN_PRELOAD", "::")
    import h5py

    while h5py.h5pl.size() > 0:
        h5py.h5pl.remove(0)
    return h5py


def _dataset_problem(h5py, dset, path: str) -> Blocked | None:
    if dset.is_virtual:
        for source in dset.virtual_sources():
            if source.file_name not in (".", ""):
                return Blocked(path, "external",
                               f"virtual dataset with a source in another file ({source.file_name}); not followed")
    if dset.external:
        name = dset.external[0][0]
        name = name.decode("utf-8", "replace") if isinstance(name, bytes) else str(name)
        return Blocked(path, "external", f"external raw storage in another file ({name}); not read")
    dcpl = dset.id.get_create_plist()
    for i in range(dcpl.get_nfilters()):
        code, _flags, _values, name = dcpl.get_filter(i)
        if not h5py.h5z.filter_avail(code):
            label = name.decode("utf-8", "replace") if isinstance(name, bytes) else str(name)
            return Blocked(path, "filter",
                           f"needs HDF5 filter {code} ({label or 'unknown'}), which is not built in; "
                           "dynamically loaded filter plugins are disabled")
    return None


class CanonicalEpisode(Episode):
    def __init__(self, ref: EpisodeRef, file_path: Path):
        super().__init__(ref)
        h5py = _h5py()
        self._file = h5py.File(file_path, "r")
        self._datasets: dict[str, object] = {}
        try:
            self._index(h5py)
            self._read_metadata()
        except Exception:
            self._file.close()
            raise

    def _index(self, h5py) -> None:
        f = self._file
        soft: list[tuple[str, str]] = []

        def visit(name: str) -> None:
            link = f.get(name, getlink=True)
            if isinstance(link, h5py.ExternalLink):
                self.blocked[name] = Blocked(name, "external",
                                             f"external link to {link.filename}:{link.path}; not followed")
            elif isinstance(link, h5py.SoftLink):
                soft.append((name, link.path))
            else:
                obj = f.get(name)
                if isinstance(obj, h5py.Dataset):
                    self._add(h5py, name, obj)

        f.visit_links(visit)
        # A soft link is followed only onto a plain dataset of this file already indexed,
        # so it can never lead through an external link.
        for name, target in soft:
            target = target.lstrip("/")
            if target in self._datasets:
                self._datasets[name] = self._datasets[target]
                self.arrays[name] = self.arrays[target]
            elif target in self.blocked:
                self.blocked[name] = self.blocked[target]

    def _add(self, h5py, name: str, dset) -> None:
        problem = _dataset_problem(h5py, dset, name)
        if problem is not None:
            self.blocked[name] = problem
            return
        self._datasets[name] = dset
        self.arrays[name] = ArrayInfo(
            shape=tuple(int(s) for s in dset.shape), dtype=str(dset.dtype),
            chunks=tuple(dset.chunks) if dset.chunks else None, compression=dset.compression,
        )

    def _read_metadata(self) -> None:
        if "metadata" not in self._file.attrs:
            return
        value = self._file.attrs["metadata"]
        if isinstance(value, bytes):
            try:
                value = value.decode("utf-8")
            except UnicodeDecodeError:
                self.metadata_error = "the metadata attribute is not UTF-8 text"
                return
        if isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind in "OSU":
            value = value.item()
            value = value.decode("utf-8", "replace") if isinstance(value, bytes) else value
        if isinstance(value, str):
            self.metadata_raw = value
        else:
            self.metadata_error = f"the metadata attribute is {type(value).__name__}, not a JSON string"

    def read(self, path: str) -> np.ndarray:
        return self._datasets[path][()]

    def read_slice(self, path: str, start: int, stop: int) -> np.ndarray:
        return self._datasets[path][start:stop]

    def close(self) -> None:
        self._file.close()


def open_canonical(root: Path, ref: EpisodeRef) -> CanonicalEpisode:
    return CanonicalEpisode(ref, root / ref.path)


def looks_canonical(h5file) -> bool:
    """A canonical episode has a /timestamps dataset or observations/actions groups of datasets."""
    import h5py

    if "timestamps" in h5file and isinstance(h5file.get("timestamps", getlink=True), h5py.HardLink):
        return True
    for group in ("observations", "actions"):
        link = h5file.get(group, getlink=True)
        if isinstance(link, h5py.HardLink) and isinstance(h5file[group], h5py.Group):
            return True
    return False


def parse_metadata(raw: str) -> dict:
    """Decode episode metadata; deeply nested JSON is refused, not a crash."""
    try:
        value = json.loads(raw)
    except RecursionError:
        raise ValueError("metadata JSON is nested too deeply") from None
    if not isinstance(value, dict):
        raise ValueError(f"metadata JSON is a {type(value).__name__}, not an object")
    return value
