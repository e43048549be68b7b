"""Diffusion Policy replay buffers: a zarr v2 store read with numpy alone (no zarr package).

The layout diffusion_policy's ``ReplayBuffer`` loads, and the one ``export --to
diffusion-policy`` writes::

    <store>/.zgroup, data/.zgroup, meta/.zgroup
    <store>/data/<key>/.zarray + chunk files       (N, ...) every episode's rows, concatenated
    <store>/meta/episode_ends/.zarray + chunks    (E,) exclusive end row of each episode
    config.yaml                                   beside the store (democli's export): fps, splits

The input is the store itself or a folder holding one ``*.zarr`` store (democli's
``replay_buffer.zarr``). Episodes are ``episode_NNNNNN`` with the episode index as locator; the
ref's path is the store's ``.zgroup`` and every other file of the store (and ``config.yaml``)
travels with it into a version's ``sources/``. Arrays are presented by role: ``data/action*``
-> ``actions/<key>`` (``action`` as ``actions/action``), ``data/timestamp_measured`` (or
``data/timestamp``) -> the clock, ``data/reward``/``done``/``success`` -> ``steps/<signal>``,
every other key -> ``observations/<key>``. A store without a clock gets one derived from
``config.yaml``'s ``fps``, else the contract's rate (F210 says so). Only what the writer uses is
read: uncompressed chunks, C or F order, ``.`` or ``/`` dimension separators; a compressed or
filtered array is blocked with its codec named (the contract's rules see the key as absent).
"""

from __future__ import annotations

import itertools
import json
import math
import os
from pathlib import Path

import numpy as np

from democli.errors import InputError
from democli.formats.episode import ArrayInfo, Blocked, Episode, EpisodeRef, step_signal
from democli.safepath import is_inside, read_regular

STORE = "replay_buffer.zarr"  # the store democli's export writes
CONFIG = "config.yaml"
CLOCKS = ("timestamp_measured", "timestamp")
META_LIMIT = 1 << 20  # a .zarray, .zgroup or config.yaml: a few hundred bytes in practice
MAX_CHUNK_BYTES = 256 << 20  # as the HDF5 readers: a larger declared chunk is refused unread


def is_store(path: Path) -> bool:
    """A zarr v2 group with data/ and meta/episode_ends (ReplayBuffer's layout)."""
    return all((path / p).is_file() for p in (".zgroup", "data/.zgroup", "meta/episode_ends/.zarray"))


def store_of(path: Path) -> Path | None:
    """The store: path itself, else its one ``*.zarr`` subfolder (not reached through a link out)."""
    if not path.is_dir():
        return None
    if is_store(path):
        return path
    found = [
        p
        for p in sorted(path.glob("*.zarr"))
        if p.is_dir() and not p.name.startswith(".") and is_inside(path, p) and is_store(p)
    ]
    return found[0] if len(found) == 1 else None


def _json(path: Path, what: str) -> dict:
    try:
        value = json.loads(read_regular(path, META_LIMIT, what=what).decode("utf-8"))
    except InputError as exc:
        raise InputError(f"{path}: cannot read it: {exc.message}") from None
    except (OSError, ValueError, RecursionError) as exc:
        raise InputError(f"{path}: cannot read it: {type(exc).__name__}: {exc}") from None
    if not isinstance(value, dict):
        raise InputError(f"{path}: not a JSON object")
    return value


class ZArray:
    """One zarr v2 array's metadata, checked before any chunk is read."""

    def __init__(self, path: Path):
        self.path = path
        meta = _json(path / ".zarray", "zarr array metadata")
        self.problem: str | None = None
        try:
            self.shape = tuple(int(d) for d in meta["shape"])
            self.chunks = tuple(int(d) for d in meta["chunks"])
            self.dtype = np.dtype(meta["dtype"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{path}/.zarray: shape, chunks or dtype unreadable ({exc})") from None
        if meta.get("zarr_format") != 2:
            raise InputError(f"{path}/.zarray: zarr_format {meta.get('zarr_format')!r}, not 2")
        if len(self.chunks) != len(self.shape) or any(c < 1 for c in self.chunks) or any(d < 0 for d in self.shape):
            raise InputError(f"{path}/.zarray: chunks {list(self.chunks)} do not fit shape {list(self.shape)}")
        if self.dtype.hasobject or self.dtype.kind not in "biuf":
            self.problem = f"dtype {meta['dtype']} is not numeric"
        elif meta.get("compressor") is not None:
            self.problem = f"compressed with {meta['compressor'].get('id', meta['compressor'])!s}; democli reads uncompressed stores"
        elif meta.get("filters"):
            self.problem = "stored through zarr filters; democli reads unfiltered stores"
        elif math.prod(self.chunks) * self.dtype.itemsize > MAX_CHUNK_BYTES:
            self.problem = f"a chunk of {list(self.chunks)} is over {MAX_CHUNK_BYTES >> 20} MiB"
        self.order = meta.get("order", "C")
        self.sep = meta.get("dimension_separator") or "."
        if self.order not in ("C", "F") or self.sep not in (".", "/"):
            self.problem = self.problem or f"order {self.order!r} / separator {self.sep!r} unsupported"
        fill = meta.get("fill_value")
        self.fill = 0 if fill is None or isinstance(fill, str) else fill

    def rows(self, start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) along the first axis; a missing chunk is the fill value (zarr's rule)."""
        if self.problem:
            raise InputError(f"{self.path}: {self.problem}")
        stop = min(stop, self.shape[0]) if self.shape else 0
        start = min(start, stop)
        out = np.full((stop - start, *self.shape[1:]), self.fill, dtype=self.dtype)
        if stop <= start:
            return out
        c0 = self.chunks[0]
        grid = [range(-(-s // c)) for s, c in zip(self.shape[1:], self.chunks[1:])]
        nbytes = math.prod(self.chunks) * self.dtype.itemsize
        for i0 in range(start // c0, -(-stop // c0)):
            for rest in itertools.product(*grid):
                index = (i0, *rest)
                file = (
                    self.path.joinpath(*map(str, index)) if self.sep == "/" else self.path / ".".join(map(str, index))
                )
                if not os.path.lexists(file):
                    continue
                raw = read_regular(file, nbytes, what="zarr chunk")
                if len(raw) != nbytes:
                    raise InputError(
                        f"{file}: {len(raw)} bytes, a chunk of {list(self.chunks)} {self.dtype} is {nbytes}"
                    )
                block = np.frombuffer(raw, dtype=self.dtype).reshape(self.chunks, order=self.order)
                lo = [i * c for i, c in zip(index, self.chunks)]
                src = [slice(0, min(c, s - o)) for c, s, o in zip(self.chunks, self.shape, lo)]
                a, b = max(start, lo[0]), min(stop, lo[0] + c0)
                src[0] = slice(a - lo[0], b - lo[0])
                dst = [slice(a - start, b - start)] + [slice(o, o + s.stop) for o, s in zip(lo[1:], src[1:])]
                out[tuple(dst)] = block[tuple(src)]
        return out


def _files(store: Path) -> list[Path]:
    """Every regular file of the store, sorted; links are not followed (nothing outside IN is read)."""
    out = []
    for dirpath, dirnames, filenames in os.walk(store, followlinks=False):
        dirnames.sort()
        out.extend(Path(dirpath) / f for f in sorted(filenames) if not os.path.islink(os.path.join(dirpath, f)))
    return out


def _keys(store: Path) -> list[str]:
    data = store / "data"
    return sorted(
        e.name
        for e in os.scandir(data)
        if not e.name.startswith(".") and e.is_dir(follow_symlinks=False) and (data / e.name / ".zarray").is_file()
    )


def _config(folder: Path) -> dict:
    path = folder / CONFIG
    if not path.is_file():
        return {}
    import yaml

    try:
        value = yaml.safe_load(read_regular(path, META_LIMIT, what="replay buffer config").decode("utf-8"))
    except (InputError, ValueError, yaml.YAMLError):
        return {}
    return value if isinstance(value, dict) else {}


def _ends(store: Path) -> list[int]:
    arr = ZArray(store / "meta" / "episode_ends")
    ends = arr.rows(0, arr.shape[0] if arr.shape else 0)
    if arr.dtype.kind not in "iu" or ends.ndim != 1:
        raise InputError(f"{store}/meta/episode_ends: {ends.ndim}-D {arr.dtype}, not a list of row counts")
    ends = [int(e) for e in ends.tolist()]
    if any(b < a for a, b in zip([0, *ends], ends)):
        raise InputError(f"{store}/meta/episode_ends: not increasing ({ends[:5]}...)")
    return ends


def _fps(config: dict) -> float | None:
    fps = config.get("fps")
    return float(fps) if isinstance(fps, (int, float)) and not isinstance(fps, bool) and fps > 0 else None


def presented(key: str) -> str:
    """Where a ``data/<key>`` array is presented (the clock's keys are handled apart)."""
    signal = step_signal(key)
    if signal is not None:
        return signal
    if key == "action":
        return "actions/action"
    if key.startswith("action"):
        return "actions/" + key
    return "observations/" + key


class ReplayBufferEpisode(Episode):
    def __init__(self, ref: EpisodeRef, store: Path, ends: list[int], fps: float | None):
        super().__init__(ref)
        index = int(ref.locator)
        if not 0 <= index < len(ends):
            raise InputError(f"{store}: no episode {index} (meta/episode_ends lists {len(ends)})")
        self._start, self._stop = (ends[index - 1] if index else 0), ends[index]
        n = self._stop - self._start
        self.native: dict[str, str] = {}
        self._arrays: dict[str, ZArray] = {}
        self.derived_clock = True
        keys = _keys(store)
        clock = next((k for k in CLOCKS if k in keys), None)
        for key in keys:
            arr = ZArray(store / "data" / key)
            path = "timestamps" if key == clock else presented(key)
            if arr.problem:
                self.blocked[path] = Blocked(path, "filter", f"data/{key}: {arr.problem}")
                continue
            if key == clock and arr.shape[1:] not in ((), (1,)):
                path = presented(key)
            self._arrays[path] = arr
            self.native[f"data/{key}"] = path
            if path == "timestamps":
                self.derived_clock = False
                self.arrays[path] = ArrayInfo((n,), "float64")
            else:
                self.arrays[path] = ArrayInfo((n, *arr.shape[1:]), arr.dtype.name, arr.chunks)
        self.fps = fps
        self.metadata_raw = json.dumps({"episode_index": index}, sort_keys=True)

    def read(self, path: str) -> np.ndarray:
        return self.read_slice(path, 0, self.arrays[path].frames)

    def read_slice(self, path: str, start: int, stop: int) -> np.ndarray:
        n = self._stop - self._start
        start, stop = max(0, min(start, n)), max(0, min(stop, n))
        value = self._arrays[path].rows(self._start + start, self._start + max(start, stop))
        if path == "timestamps":
            return value.reshape(len(value)).astype(np.float64)
        return value


def _locate(root: Path, ref: EpisodeRef) -> Path:
    return (root / ref.path).parent


def open_replay_buffer(root: Path, ref: EpisodeRef) -> Episode:
    store = _locate(root, ref)
    config = _config(store.parent) if store != Path(root) else {}  # never read beside IN
    return ReplayBufferEpisode(ref, store, _ends(store), _fps(config))


def list_replay_buffer(path: Path, one_file: bool):
    from democli.formats import Listing

    store = store_of(path)
    if store is None:
        raise InputError(f"{path}: not a zarr v2 replay buffer (no .zgroup, data/ and meta/episode_ends)")
    rel = store.relative_to(path).as_posix()
    marker = f"{rel}/.zgroup" if rel != "." else ".zgroup"
    ends = _ends(store)
    refs = tuple(EpisodeRef(f"episode_{i:06d}", marker, str(i), "diffusion-policy") for i in range(len(ends)))
    support = sorted(p.relative_to(path).as_posix() for p in _files(store) if p.relative_to(path).as_posix() != marker)
    if (path / CONFIG).is_file() and store != path:
        support.append(CONFIG)
    config = _config(store.parent) if store != path else {}
    facts = {
        "format": "diffusion-policy",
        "derived_clock": not any(k in _keys(store) for k in CLOCKS),
        "fps": _fps(config),
        "episode_ends": ends,
        "keys": _keys(store),
    }
    return Listing(refs, tuple(sorted(support)), facts)


def companions(root: Path, ref: EpisodeRef) -> list[str]:
    """Every file of the store: an episode's rows live in the shared chunk files."""
    store = _locate(root, ref)
    marker = Path(ref.path).as_posix()
    return sorted(p.relative_to(root).as_posix() for p in _files(store) if p.relative_to(root).as_posix() != marker)


def _reader():
    from democli.formats import Reader

    return Reader("diffusion-policy", open_replay_buffer, list_replay_buffer, companions=companions)


READER = _reader()
