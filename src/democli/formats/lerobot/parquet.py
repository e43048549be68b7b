"""Reading a LeRobot data file: one open ``ParquetFile`` and one decoded table per process,
only the row groups whose ``episode_index`` statistics admit the episode, each episode's row
range, and a column as a numpy array (or why it cannot be one).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from democli.errors import InputError
from democli.safepath import h5_source

_TABLES: dict[tuple, object] = {}  # one decoded data file per process: v3 files hold many episodes


class ParquetUnreadable(ValueError):
    """A parquet file pyarrow cannot decode; the message names the file, not the machine path."""


BATCH_ROWS = 1 << 16  # rows decoded at a time: an episode's slice spans at most two batches


def read_parquet(
    path: Path, columns: list[str] | None = None, schema_filter: bool = False, row_groups: tuple[int, ...] | None = None
):
    """The columns of ``path`` (those it holds, with ``schema_filter``) from the given row groups
    (all when None), decoded on one thread.

    Read as batches through a buffered stream rather than ``read_table``: pyarrow then holds one
    column chunk's pages at a time instead of every compressed chunk of the row group, which at
    lerobot's one row group per file was ~40 MB more peak memory per worker for a 25 MB file.
    pyarrow's many error types (ArrowInvalid, OSError, ...) become ParquetUnreadable; running
    out of memory is not a damaged file and propagates (a worker's limit makes it F106).
    """
    import pyarrow as pa

    f = _parquet_file(path)
    try:
        schema = f.schema_arrow
        if columns is not None:
            absent = [c for c in columns if c not in schema.names]
            if absent and not schema_filter:
                raise ParquetUnreadable(f"it has no column {absent[0]}")
            columns = [c for c in columns if c in schema.names]
        batches = list(
            f.iter_batches(
                batch_size=BATCH_ROWS,
                columns=columns,
                use_threads=False,
                row_groups=list(row_groups) if row_groups is not None else None,
            )
        )
        if batches:
            return pa.Table.from_batches(batches)
        empty = schema.empty_table()
        return empty.select(columns) if columns is not None else empty
    except (MemoryError, ParquetUnreadable):
        raise
    except Exception as exc:
        raise ParquetUnreadable(_first_line(exc).replace(str(path), path.name)) from None


def _parquet_rows(path: Path, skip_prefix: str | None = None) -> list[dict]:
    try:
        columns = None
        if skip_prefix:
            columns = [n for n in _parquet_file(path).schema_arrow.names if not n.startswith(skip_prefix)]
        return read_parquet(path, columns).to_pylist()
    except ParquetUnreadable as exc:
        raise InputError(
            f"{path}: cannot read LeRobot metadata: {exc}", hint="restore this file from the original dataset"
        ) from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


WINDOW_ROWS = 1 << 14  # rows of consecutive row groups decoded together (~55 episodes of 300 frames)


def _table(path: Path, columns: list[str], index: int | None = None):
    """The decoded rows of ``path`` that hold episode ``index`` (every row when None), and their
    episode row ranges: ``decoded(...)`` without the rest."""
    table, ranges, _arrays, _exact = decoded(path, columns, index)
    return table, ranges


def decoded(path: Path, columns: list[str], index: int | None = None):
    """(table, row ranges, numpy columns, rows of the episode's own groups) for episode ``index``
    of ``path``. One such table is kept per process: the episodes of a window are read from one
    decode, and each column is converted to numpy once per table (``whole_column``), not once
    per episode.

    Only the row groups whose ``episode_index`` statistics admit the episode are decoded, with
    the row groups that follow it up to ``WINDOW_ROWS`` rows: a writer that starts a row group
    per episode (democli's exporter, the bench generator) then costs one decode per window of
    about 55 episodes, not one per episode, and a worker holds at most a window's rows. A file
    of one row group, as lerobot writes them, is decoded whole, as before. The last element is
    how many rows the episode's own groups hold (the file's, when it is decoded whole): its
    share of the file's bytes is reckoned on those, whatever else the window holds.
    """
    st = path.stat()
    ident = (str(path), st.st_size, st.st_mtime_ns)
    groups = _groups_holding(path, ident, index)
    cols = tuple(columns)
    for key, entry in _TABLES.items():
        window = key[4]
        if key[:4] == (*ident, cols) and (window == groups or _within(groups, window)):
            return entry[0], entry[1], entry[2], _exact_rows(path, groups, entry[0])
    window = _window(path, groups)
    import pyarrow as pa

    if any(k[0] != ident[0] for k in _TABLES):
        # The previous file's pages: mimalloc keeps them. Not between row groups of one
        # file: the next decode would fault every page in afresh (0.4 ms an episode).
        pa.default_memory_pool().release_unused()
    _TABLES.clear()
    # One thread: democli already runs one reader per core; decoding threads on top only
    # contend for the same cores and each keeps its own allocator arena (~25 MB a file).
    table = read_parquet(path, columns, schema_filter=True, row_groups=window)
    entry = (table, _row_ranges(table), {})
    _TABLES[(*ident, cols, window)] = entry
    return entry[0], entry[1], entry[2], _exact_rows(path, groups, table)


def _consecutive(groups: tuple[int, ...] | None) -> bool:
    return bool(groups) and list(groups) == list(range(groups[0], groups[-1] + 1))  # type: ignore[index]


def _within(groups: tuple[int, ...] | None, window: tuple[int, ...] | None) -> bool:
    """Whether a decoded window holds all of an episode's (consecutive) groups."""
    return _consecutive(groups) and window is not None and groups[0] >= window[0] and groups[-1] <= window[-1]  # type: ignore[index]


def _window(path: Path, groups: tuple[int, ...] | None) -> tuple[int, ...] | None:
    """``groups`` and the row groups after them up to ``WINDOW_ROWS`` rows in all. Groups that are
    not consecutive (a malformed file) are decoded alone: rows between them would join the
    episode's row range."""
    if not _consecutive(groups):
        return groups
    assert groups is not None
    meta = _parquet_file(path).metadata
    last, rows = groups[-1], sum(meta.row_group(g).num_rows for g in groups)
    while last + 1 < meta.num_row_groups and rows + meta.row_group(last + 1).num_rows <= WINDOW_ROWS:
        last += 1
        rows += meta.row_group(last).num_rows
    return tuple(range(groups[0], last + 1))


def _exact_rows(path: Path, groups: tuple[int, ...] | None, table) -> int:
    if groups is None:
        return int(table.num_rows)
    meta = _parquet_file(path).metadata
    return sum(meta.row_group(g).num_rows for g in groups)


def whole_column(arrays: dict, table, name: str, feature: dict) -> np.ndarray | None:
    """Column ``name`` of a decoded table as one read-only numpy array, converted once per table
    and kept in ``arrays`` (``decoded``'s third element); None when the column must be taken
    episode by episode: not a numeric feature, nulls anywhere (an episode without them converts
    to another dtype), lists of unequal lengths or any other reason ``unpresentable`` gives.
    When it is not None, every episode's rows of the column are presentable and their
    ``column_array`` is this array's rows."""
    if name not in arrays:
        arr = None
        if name in table.column_names and feature.get("dtype") not in ("string", "image", "video"):
            column = table.column(name)
            if _numeric(column.type) and not column.null_count and unpresentable(column, feature) is None:
                try:
                    arr = column_array(column)
                except ValueError:
                    arr = None
                if arr is not None:
                    arr.flags.writeable = False
        arrays[name] = arr
    return arrays[name]


# file -> each row group's episode_index (min, max), and the groups of each index when narrow
_GROUPS: dict[tuple, tuple[list[tuple[int, int]], dict[int, tuple[int, ...]] | None] | None] = {}


def _groups_holding(path: Path, ident: tuple, index: int | None) -> tuple[int, ...] | None:
    """Row groups whose episode_index range includes ``index``; None means all of them (one row
    group, no statistics, no index asked, or statistics that admit every group)."""
    if index is None:
        return None
    if ident not in _GROUPS:
        if len(_GROUPS) > 64:
            _GROUPS.clear()
        ranges = _episode_ranges_of_groups(path)
        _GROUPS[ident] = (ranges, _index_groups(ranges)) if ranges else None
    found = _GROUPS[ident]
    if found is None:
        return None
    ranges, by_index = found
    if len(ranges) == 1:
        return None
    hits = (
        by_index.get(index, ())
        if by_index is not None
        else tuple(i for i, (lo, hi) in enumerate(ranges) if lo <= index <= hi)
    )
    return hits if len(hits) < len(ranges) else None


def _index_groups(ranges: list[tuple[int, int]]) -> dict[int, tuple[int, ...]] | None:
    """episode index -> the row groups that can hold it, when the ranges are narrow (a row group
    per episode or per few, as writers make them); None for wide ones, scanned per episode."""
    if sum(hi - lo + 1 for lo, hi in ranges) > 4 * len(ranges) + 64:
        return None
    out: dict[int, list[int]] = {}
    for g, (lo, hi) in enumerate(ranges):
        for index in range(lo, hi + 1):
            out.setdefault(index, []).append(g)
    return {k: tuple(v) for k, v in out.items()}


def _parquet_file(path: Path):
    """One open ParquetFile per process: its footer (a few hundred bytes a row group) is parsed
    once, not once per episode read from it."""
    import pyarrow.parquet as pq

    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    if key not in _OPEN:
        close_files()
        try:
            # opened by the name of the descriptor safepath checked: a FIFO or device at a data
            # file's name (open() blocked on a FIFO for ever) is an unreadable file, F101
            with h5_source(path) as name:
                _OPEN[key] = pq.ParquetFile(name, buffer_size=1 << 20, pre_buffer=False)
        except MemoryError:
            raise
        except Exception as exc:
            text = _first_line(exc)
            text = text.split(": ", 1)[-1] if isinstance(exc, InputError) else text
            raise ParquetUnreadable(
                re.sub(r"/proc/self/fd/\d+", path.name, text.replace(str(path), path.name))
            ) from None
    return _OPEN[key]


_OPEN: dict[tuple, object] = {}


def close_files() -> None:
    """Close the open data file: the driver calls it once done, so forked workers share no handle."""
    for f in _OPEN.values():
        f.close()
    _OPEN.clear()


def _episode_ranges_of_groups(path: Path) -> list[tuple[int, int]] | None:
    try:
        meta = _parquet_file(path).metadata
        out = []
        for g in range(meta.num_row_groups):
            group = meta.row_group(g)
            stats = None
            for c in range(group.num_columns):
                column = group.column(c)
                if column.path_in_schema == "episode_index":
                    stats = column.statistics
                    break
            if (
                stats is None
                or not stats.has_min_max
                or stats.null_count
                or not isinstance(stats.min, int)
                or not isinstance(stats.max, int)
            ):
                return None  # no usable statistics in one group: read the whole file
            out.append((stats.min, stats.max))
        return out
    except MemoryError:
        raise
    except Exception:  # a damaged footer (names not UTF-8, ...): read_parquet then reports the file
        return None


def _row_ranges(table) -> dict[int, tuple[int, int]] | None:
    """episode index -> (first row, one past its last row), found once per data file."""
    if "episode_index" not in table.column_names:
        return None
    idx = table.column("episode_index").to_numpy(zero_copy_only=False)
    if not len(idx):
        return {}
    if idx.dtype.kind in "iu" and idx[0] == idx[-1] and (idx == idx[0]).all():  # one episode's row group
        return {int(idx[0]): (0, len(idx))}
    if idx.dtype.kind not in "iu":  # nulls or floats in a malformed file: match each episode as stored
        return (
            {
                int(v): (int(np.flatnonzero(idx == v)[0]), int(np.flatnonzero(idx == v)[-1]) + 1)
                for v in np.unique(idx[np.isfinite(idx)]).tolist()
                if float(v).is_integer()
            }
            if idx.dtype.kind == "f"
            else None
        )
    values, first = np.unique(idx, return_index=True)
    _, last_rev = np.unique(idx[::-1], return_index=True)
    last = len(idx) - 1 - last_rev
    return {int(v): (int(a), int(b) + 1) for v, a, b in zip(values.tolist(), first.tolist(), last.tolist())}


def column_array(column) -> np.ndarray:
    """A parquet column as a (rows, ...) numpy array; lists of equal length become a 2-D array."""
    import pyarrow as pa
    import pyarrow.compute as pc

    col = column.combine_chunks() if hasattr(column, "combine_chunks") else column
    t = col.type
    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
        n = len(col)
        if n == 0:
            return np.zeros((0, t.list_size if pa.types.is_fixed_size_list(t) else 0), dtype=np.float32)
        if not pa.types.is_fixed_size_list(t):
            lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
            if len(set(lengths.tolist())) != 1:
                raise ValueError(f"rows hold lists of different lengths ({int(lengths.min())}-{int(lengths.max())})")
        inner = column_array(pc.list_flatten(col))
        return inner.reshape((n, -1) + inner.shape[1:])
    return col.to_numpy(zero_copy_only=False)


def _numeric(t) -> bool:
    import pyarrow as pa

    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
        return _numeric(t.value_type)
    return pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t)


def unpresentable(column, feature: dict) -> str | None:
    """Why a column declared numeric cannot be presented as one array, or None."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if feature.get("dtype") in ("string", "image", "video"):
        return None
    t = column.type
    if not _numeric(t):
        return f"holds {t}, info.json declares {feature.get('dtype')}"
    if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
        if column.null_count:
            return "has empty (null) rows"
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        lengths = pc.min_max(pc.list_value_length(column))
        if lengths["min"].as_py() != lengths["max"].as_py():
            return f"holds lists of different lengths ({lengths['min'].as_py()}-{lengths['max'].as_py()})"
    return None
