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
from typing import TYPE_CHECKING

import numpy as np

from democli.formats.episode import ArrayInfo, Blocked, Episode, EpisodeRef
from democli.safepath import h5_open

if TYPE_CHECKING:
    from democli.formats.writer import StoredFrames

# HDF5 decompresses a whole chunk to read any element of it, so a compressed chunk larger than
# this (a few KB of gzip'd zeros can declare gigabytes) is refused from its declared shape,
# before anything is read. 256 MiB is over 20x a 1080p RGB frame: real writers chunk far smaller.
MAX_CHUNK_BYTES = 256 << 20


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


def _text(value) -> str:
    return value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)


def _dataset_problem(
    h5py, dcpl, path: str, itemsize: int = 1, layout: int | None = None, filters: list | None = None
) -> Blocked | None:
    """Why a dataset must not be read, from its creation properties alone (nothing is opened).
    ``layout`` and ``filters`` (each ``dcpl.get_filter(i)``) when the caller has them already."""
    if layout is None:
        layout = dcpl.get_layout()
    if layout == h5py.h5d.VIRTUAL:
        for i in range(dcpl.get_virtual_count()):
            source = _text(dcpl.get_virtual_filename(i))
            if source not in (".", ""):
                return Blocked(
                    path, "external", f"virtual dataset with a source in another file ({source}); not followed"
                )
    if dcpl.get_external_count():
        name = _text(dcpl.get_external(0)[0])
        return Blocked(path, "external", f"external raw storage in another file ({name}); not read")
    if filters is None:
        filters = [dcpl.get_filter(i) for i in range(dcpl.get_nfilters())]
    for code, _flags, _values, name in filters:
        if not h5py.h5z.filter_avail(code):
            return Blocked(
                path,
                "filter",
                f"needs HDF5 filter {code} ({_text(name) or 'unknown'}), which is not built in; "
                "dynamically loaded filter plugins are disabled",
            )
    if layout == h5py.h5d.CHUNKED and filters:
        chunk = tuple(int(n) for n in dcpl.get_chunk())
        size = int(np.prod(chunk, dtype=np.float64)) * max(1, itemsize)
        if size > MAX_CHUNK_BYTES:
            return Blocked(
                path,
                "chunk",
                f"compressed chunks of shape {chunk} decompress to {size / 2**20:,.0f} MiB "
                f"each (limit {MAX_CHUNK_BYTES >> 20} MiB); not read",
            )
    return None


_FILTER_NAMES = {1: "gzip", 2: "shuffle", 3: "fletcher32", 4: "szip", 32000: "lzf"}


_DTYPE_NAMES: dict[np.dtype, str] = {}  # str(dtype) of the plain numeric dtypes seen: 12 us a call


def _dtype_name(dtype: np.dtype) -> str:
    if dtype.fields is not None or dtype.metadata is not None:  # compound, enum, string: as they are
        return str(dtype)
    name = _DTYPE_NAMES.get(dtype)
    if name is None:
        name = _DTYPE_NAMES[dtype] = str(dtype)
    return name


def describe_dataset(h5py, path: str, dsid) -> ArrayInfo | Blocked:
    """Shape, dtype, chunks and compression of a low-level dataset id, or why it must not be read.
    Each creation property is read once (opening is most of a small episode's cost)."""
    dcpl = dsid.get_create_plist()
    dtype = dsid.dtype
    layout = dcpl.get_layout()
    filters = [dcpl.get_filter(i) for i in range(dcpl.get_nfilters())]
    problem = _dataset_problem(h5py, dcpl, path, dtype.itemsize, layout, filters)
    if problem is not None:
        return problem
    chunks = tuple(dcpl.get_chunk()) if layout == h5py.h5d.CHUNKED else None
    compression = next((_FILTER_NAMES.get(f[0], str(f[0])) for f in filters if f[0] not in (2, 3)), None)
    return ArrayInfo(
        shape=tuple(int(n) for n in dsid.shape), dtype=_dtype_name(dtype), chunks=chunks, compression=compression
    )


class _Handle:
    """A dataset opened low-level while indexing. Plain integer and float arrays (what h5py's own
    fast path reads) are read with one H5Dread into a new array, the way h5py reads them, without
    building an h5py.Dataset (its construction cost as much as the read of a small array); anything
    else (strings, compounds, enums, scalars, empty arrays, a slice out of bounds) is read by h5py."""

    __slots__ = ("dsid", "shape", "dtype", "plain", "_wrapped")

    def __init__(self, dsid, info: ArrayInfo):
        self.dsid = dsid
        self.shape = info.shape
        self.dtype = dsid.dtype
        self.plain = (
            len(self.shape) >= 1
            and self.dtype.kind in "iuf"
            and self.dtype.fields is None
            and self.dtype.metadata is None
            and all(n > 0 for n in self.shape)
        )
        self._wrapped = None

    def dataset(self):
        if self._wrapped is None:
            import h5py

            self._wrapped = h5py.Dataset(self.dsid)
        return self._wrapped

    def read(self) -> np.ndarray:
        if not self.plain:
            return self.dataset()[()]
        import h5py

        out = np.empty(self.shape, self.dtype)
        self.dsid.read(h5py.h5s.ALL, h5py.h5s.ALL, out)
        return out

    def read_rows(self, start: int, stop: int) -> np.ndarray:
        if not (self.plain and 0 <= start < stop <= self.shape[0]):
            return self.dataset()[start:stop]
        import h5py

        rows = (stop - start,) + self.shape[1:]
        space = self.dsid.get_space()
        space.select_hyperslab((start,) + (0,) * (len(self.shape) - 1), rows)
        out = np.empty(rows, self.dtype)
        self.dsid.read(h5py.h5s.create_simple(rows), space, out)
        return out


def _within(name: str, groups: tuple[str, ...] | None) -> bool:
    return groups is None or any(name == g or name.startswith(g + "/") for g in groups)


class CanonicalEpisode(Episode):
    """One canonical episode file. With ``groups`` (top-level names, e.g. ``("actions",)``) only
    the datasets at or under them are opened and described, and the metadata is not read: for a
    stage that reads nothing else (dedup). ``arrays`` and ``blocked`` then hold that part only
    (external links are listed wherever they are: listing them opens nothing)."""

    def __init__(self, ref: EpisodeRef, file_path: Path, groups: tuple[str, ...] | None = None):
        super().__init__(ref)
        h5py = _h5py()
        self._file = h5_open(h5py, file_path)
        self._datasets: dict[str, _Handle] = {}
        try:
            self._index(h5py, groups)
            if groups is None:
                self._read_metadata(h5py)
        except Exception:
            self._file.close()
            raise

    def _index(self, h5py, groups: tuple[str, ...] | None = None) -> None:
        """List every link with the low-level API: nothing is resolved or opened except plain
        datasets reached by hard links, and those only to read their creation properties."""
        fid = self._file.id
        soft: list[tuple[str, str]] = []
        hard: list[tuple[str, bytes]] = []

        def visit(raw: bytes, info) -> None:
            name = raw.decode("utf-8", "replace")
            if info.type == h5py.h5l.TYPE_EXTERNAL:
                filename, target = fid.links.get_val(raw)
                self.blocked[name] = Blocked(
                    name, "external", f"external link to {_text(filename)}:{_text(target)}; not followed"
                )
            elif info.type == h5py.h5l.TYPE_SOFT:
                soft.append((name, _text(fid.links.get_val(raw))))
            elif info.type == h5py.h5l.TYPE_HARD:
                hard.append((name, raw))

        fid.links.visit(visit, info=True)
        # A hard link with links below it is a group: not opened (a refused open costs as much as
        # a dataset's). The visit reaches every group through its own hard link, so a member's
        # parent is always one of these names.
        parents = {name.rsplit("/", 1)[0] for name, _ in hard if "/" in name}
        wanted = {target.lstrip("/") for name, target in soft if _within(name, groups)}
        for name, raw in hard:
            if name not in parents and (_within(name, groups) or name in wanted):
                self._open(h5py, name, raw)
        # A soft link is followed only onto a plain dataset of this file already indexed,
        # so it can never lead through an external link.
        for name, target in soft:
            target = target.lstrip("/")
            if target in self._datasets:
                self._datasets[name] = self._datasets[target]
                self.arrays[name] = self.arrays[target]
            elif target in self.blocked:
                self.blocked[name] = self.blocked[target]

    def _open(self, h5py, name: str, raw: bytes) -> None:
        # Opened as a dataset straight away: asking the object's type first (h5o.get_info) cost
        # as much again for every dataset. A group or named type refuses to open; only then is
        # its type asked, so a dataset that fails to open still raises.
        try:
            dsid = h5py.h5d.open(self._file.id, raw)
        except Exception:
            if h5py.h5o.get_info(self._file.id, raw).type == h5py.h5o.TYPE_DATASET:
                raise
            return
        described = describe_dataset(h5py, name, dsid)
        if isinstance(described, Blocked):
            self.blocked[name] = described
        else:
            self._datasets[name] = _Handle(dsid, described)
            self.arrays[name] = described

    def _metadata_text(self, h5py) -> str | None:
        """The metadata attribute read low-level when it is what writers make it, a scalar
        variable-length UTF-8 (or plain ASCII) string: the same text as ``attrs["metadata"]``
        at a third of its cost. None for anything else, which the high-level read handles."""
        attr = h5py.h5a.open(self._file.id, b"metadata")
        htype = attr.get_type()
        if attr.shape != () or not isinstance(htype, h5py.h5t.TypeStringID) or not htype.is_variable_str():
            return None
        cset = htype.get_cset()
        if cset not in (h5py.h5t.CSET_UTF8, h5py.h5t.CSET_ASCII):
            return None
        dtype = h5py.string_dtype("utf-8" if cset == h5py.h5t.CSET_UTF8 else "ascii")
        out = np.empty((), dtype=dtype)
        attr.read(out, mtype=h5py.h5t.py_create(dtype))
        raw = out[()]
        if not isinstance(raw, bytes) or (cset == h5py.h5t.CSET_ASCII and not raw.isascii()):
            return None
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            return None

    def _read_metadata(self, h5py) -> None:
        if not h5py.h5a.exists(self._file.id, b"metadata"):
            return
        try:
            text = self._metadata_text(h5py)
        except Exception:
            text = None  # the high-level read below reports it as before
        if text is not None:
            self.metadata_raw = text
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
        return self._datasets[path].read()

    def read_slice(self, path: str, start: int, stop: int) -> np.ndarray:
        return self._datasets[path].read_rows(start, stop)

    def stored_frames(self, path: str) -> StoredFrames | None:
        """``path`` as ``writer.StoredFrames`` when it is an image stack chunked a frame a chunk
        (its frames then copied, not decoded, by a rewrite), else None. Valid while the file is open."""
        from democli.formats.writer import StoredFrames

        handle = self._datasets.get(path)
        if handle is None or not handle.plain or len(handle.shape) < 3:
            return None
        frames = StoredFrames(handle.dataset())
        return frames if frames.dataset.chunks == (1, *handle.shape[1:]) else None

    def close(self) -> None:
        self._file.close()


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
