"""HDF5 layouts other than the canonical one, through one mapped-episode class.

- the seeds' per-episode variant: ``/actions`` as one dataset (presented as
  ``actions/action``, native name ``actions``) and metadata as root attributes, either one
  JSON string or separate attributes (gathered into one JSON object);
- grouped files: many episodes as ``/episode_NNNNNN/{obs/<key>, actions, metadata}``, where
  ``metadata`` is a JSON string dataset (or group attributes) and ``timestamps`` is optional.

Like the canonical reader, nothing is followed out of the file: external links, virtual
datasets with outside sources and external storage are recorded as blocked.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from democli.formats.canonical import CanonicalEpisode, _h5py, describe_dataset
from democli.formats.episode import Blocked, Episode, EpisodeRef
from democli.safepath import h5_open


def hard_child(h5py, group, name: str):
    """``group[name]`` when ``name`` is a hard link of group (an object of this very file), else
    None: an external link is never resolved (resolving it opens the other file, outside the
    dataset), nor a soft link (its path may itself pass through an external link)."""
    try:
        link = group.get(name, getlink=True)
    except (KeyError, ValueError, OSError):
        return None
    return group.get(name) if isinstance(link, h5py.HardLink) else None


def episode_groups(h5py, group, names) -> list[str]:
    """The names (of ``names``, in group) that are episodes: groups of this file, and external
    links, listed so that the episode is reported (F103) rather than silently missing; neither
    is resolved to decide (h5py's ``group[name]`` would open an external link's file)."""
    out = []
    for name in names:
        link = group.get(name, getlink=True)
        if isinstance(link, h5py.ExternalLink) or isinstance(hard_child(h5py, group, name), h5py.Group):
            out.append(name)
    return out


def external_episode(h5py, handle, group, name: str, ref: EpisodeRef, file_path: Path):
    """The episode at ``group/name`` when it is an external link: no arrays, the link blocked
    (F103 names it), the other file never opened. None when it is not one."""
    link = group.get(name, getlink=True)
    if not isinstance(link, h5py.ExternalLink):
        return None
    episode = MappedH5Episode(ref, file_path, {}, {}, None, handle=handle)
    where = f"{group.name.rstrip('/')}/{name}"
    episode.blocked[where] = Blocked(where, "external", f"external link to {link.filename}:{link.path}; not followed")
    episode.blocked_whole = True
    return episode


def plain(value):
    """An HDF5 attribute value as JSON-able Python."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray):
        return [plain(v) for v in value.tolist()] if value.shape else plain(value.item())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def attrs_json(attrs, skip: tuple[str, ...] = ()) -> str | None:
    """Separate attributes gathered into one sorted JSON object (None when there are none)."""
    items = {k: plain(attrs[k]) for k in sorted(attrs) if k not in skip}
    if not items:
        return None
    for k, v in items.items():
        if isinstance(v, str) and v[:1] in "{[":
            try:
                items[k] = json.loads(v)
            except ValueError:
                pass
    return json.dumps(items, sort_keys=True, default=str)


def text_of(value) -> str | None:
    value = plain(value)
    return value if isinstance(value, str) else None


class MappedH5Episode(Episode):
    """An episode whose canonical paths map onto datasets of an HDF5 file (or one group of it).

    ``mapping``: canonical path -> HDF5 path. ``native`` maps the layout's own names (the
    ones a contract's ``source:`` uses) onto the canonical paths.
    """

    def __init__(
        self,
        ref: EpisodeRef,
        file_path: Path,
        mapping: dict[str, str],
        native: dict[str, str],
        metadata_raw: str | None,
        *,
        derived_clock: bool = False,
        handle=None,
    ):
        super().__init__(ref)
        h5py = _h5py()
        self._file = handle if handle is not None else h5_open(h5py, file_path)
        self._own = handle is None
        self._datasets: dict[str, object] = {}
        self.native = dict(native)
        self.derived_clock = derived_clock
        self.metadata_raw = metadata_raw
        try:
            for path, h5path in sorted(mapping.items()):
                self._add(h5py, path, h5path)
            if ref.locator is not None:  # one demo of a shared file: what its arrays take on disk
                self.stored_bytes = sum(int(d.id.get_storage_size()) for d in self._datasets.values())
        except Exception:
            self.close()
            raise

    def _add(self, h5py, path: str, h5path: str) -> None:
        f = self._file
        parts = h5path.strip("/").split("/")
        for i in range(1, len(parts) + 1):
            link = f.get("/".join(parts[:i]), getlink=True)
            if isinstance(link, h5py.ExternalLink):
                self.blocked[path] = Blocked(
                    path, "external", f"external link to {link.filename}:{link.path}; not followed"
                )
                return
            if link is None or isinstance(link, h5py.SoftLink):
                return  # absent, or a soft link: treated as absent rather than followed
        dset = f[h5path]
        if not isinstance(dset, h5py.Dataset):
            return
        described = describe_dataset(h5py, path, dset.id)
        if isinstance(described, Blocked):
            self.blocked[path] = described
            return
        self._datasets[path] = dset
        self.arrays[path] = described

    def read(self, path: str) -> np.ndarray:
        return self._datasets[path][()]

    def read_slice(self, path: str, start: int, stop: int) -> np.ndarray:
        return self._datasets[path][start:stop]

    def close(self) -> None:
        if self._own:
            self._file.close()


def group_arrays(
    h5py, group, prefix: str, canonical_group: str, *, nested: bool = False, _key: str = ""
) -> tuple[dict[str, str], dict[str, str]]:
    """Datasets under ``group`` as (canonical path -> HDF5 path, native name -> canonical path).

    Only those directly under it, unless ``nested``: then a dataset in a subgroup
    (``obs/datagen_info/eef_pose``) is presented as ``<canonical_group>/datagen_info.eef_pose``,
    its native name the full path below the episode."""
    mapping, native = {}, {}
    for key in sorted(group.keys()):
        link = group.get(key, getlink=True)
        obj = group.get(key) if isinstance(link, h5py.HardLink) else None
        name = f"{_key}.{key}" if _key else key
        here = f"{prefix}/{key}" if prefix else key
        if obj is not None and not isinstance(obj, h5py.Dataset):
            if nested and isinstance(obj, h5py.Group):
                m, n = group_arrays(h5py, obj, here, canonical_group, nested=True, _key=name)
                mapping.update(m)
                native.update(n)
            continue
        canonical = f"{canonical_group}/{name}"
        mapping[canonical] = f"{group.name}/{key}"
        native[here] = canonical
    return mapping, native


# ---------------------------------------------------------------- the seeds' per-episode variant


def open_canonical_or_variant(root: Path, ref: EpisodeRef, groups: tuple[str, ...] | None = None) -> Episode:
    """The canonical reader, which also takes the seeds' variants of it (DESIGN §3). With
    ``groups``, only those top-level groups are indexed and the metadata is not read."""
    episode = CanonicalEpisode(ref, root / ref.path, groups)
    episode.native = {}
    if "actions" in episode.arrays:  # /actions as one dataset
        episode.arrays["actions/action"] = episode.arrays.pop("actions")
        episode._datasets["actions/action"] = episode._datasets.pop("actions")
        episode.native["actions"] = "actions/action"
    elif "actions" in episode.blocked:
        episode.blocked["actions/action"] = episode.blocked.pop("actions")
    for path in episode.arrays:
        episode.native.setdefault(path, path)
    if groups is None and episode.metadata_raw is None and episode.metadata_error is None:
        episode.metadata_raw = attrs_json(episode._file.attrs)
    return episode


# ---------------------------------------------------------------- grouped files


def _grouped_episode(h5py, handle, ref: EpisodeRef, file_path: Path) -> MappedH5Episode:
    outside = external_episode(h5py, handle, handle, ref.locator, ref, file_path)
    if outside is not None:
        return outside
    g = hard_child(h5py, handle, ref.locator)
    if not isinstance(g, h5py.Group):
        raise KeyError(f"{ref.locator} is not a group of this file")
    mapping: dict[str, str] = {}
    native: dict[str, str] = {}
    for sub, group_name in (("obs", "observations"), ("observations", "observations"), ("actions", "actions")):
        sub_group = hard_child(h5py, g, sub)
        if isinstance(sub_group, h5py.Group):
            m, n = group_arrays(h5py, sub_group, sub, group_name)
            mapping.update(m)
            native.update(n)
    for name, canonical in (("actions", "actions/action"), ("action", "actions/action"), ("timestamps", "timestamps")):
        if name in g and isinstance(g.get(name, getlink=True), h5py.HardLink) and isinstance(g[name], h5py.Dataset):
            mapping[canonical] = f"{g.name}/{name}"
            native[name] = canonical
    metadata = None
    if isinstance(hard_child(h5py, g, "metadata"), h5py.Dataset):
        metadata = text_of(g["metadata"][()])
    elif "metadata" in g.attrs:
        metadata = text_of(g.attrs["metadata"])
    else:
        metadata = attrs_json(g.attrs)
    return MappedH5Episode(
        ref, file_path, mapping, native, metadata, derived_clock="timestamps" not in mapping, handle=handle
    )


def open_grouped(root: Path, ref: EpisodeRef) -> Episode:
    h5py = _h5py()
    handle = h5_open(h5py, root / ref.path)
    try:
        episode = _grouped_episode(h5py, handle, ref, root / ref.path)
    except Exception:
        handle.close()
        raise
    episode._own = True
    return episode


def list_grouped(file_path: Path, one_file: bool):
    from democli.formats import Listing

    h5py = _h5py()
    with h5_open(h5py, file_path) as f:
        groups = episode_groups(h5py, f, sorted(k for k in f.keys() if k.startswith("episode_")))
        clock = any("timestamps" in (hard_child(h5py, f, k) or {}) for k in groups)
    refs = tuple(EpisodeRef(g, "", g, "grouped") for g in groups)
    return Listing(refs, facts=None if clock else {"derived_clock": True})


def _reader():
    from democli.formats import Reader

    return Reader("grouped", open_grouped, list_grouped)


READER = _reader()
