"""Readers, registered by format name, and the one function that opens an input.

An input is a raw folder, a single episode file, or a version folder (dataset.json); each
gives a sorted list of EpisodeRef and a way to open one. Later readers register here under
their own name and are chosen by ``--input-format``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from democli.errors import InputError, UsageError
from democli.formats.detect import describe_foreign, is_hdf5_name
from democli.formats.episode import Episode, EpisodeRef


@dataclass(frozen=True)
class Reader:
    name: str
    open: Callable[[Path, EpisodeRef], Episode]


READERS: dict[str, Reader] = {}


def register_reader(reader: Reader) -> None:
    if reader.name in READERS:
        raise ValueError(f"reader {reader.name!r} registered twice")
    READERS[reader.name] = reader


def _register_builtin() -> None:
    from democli.formats.canonical import open_canonical

    register_reader(Reader("canonical", open_canonical))


_register_builtin()


@dataclass(frozen=True)
class Input:
    """An opened input: where episodes live, their refs sorted by id, and what was set aside."""

    root: Path
    format: str
    refs: tuple[EpisodeRef, ...]
    manifest: dict | None = None
    outside_links: tuple[str, ...] = field(default=())  # symlinks leading out of the input, not followed

    def open(self, ref: EpisodeRef) -> Episode:
        return READERS[ref.format].open(self.root, ref)


def episode_id(rel: str) -> str:
    """DESIGN §3: the path relative to IN without its extension, '/' replaced by '__'."""
    stem = rel.rsplit(".", 1)[0] if "." in rel.rsplit("/", 1)[-1] else rel
    return stem.replace("/", "__")


def _walk(root: Path, follow_symlinks: bool) -> tuple[list[str], list[str]]:
    """Episode files below root in sorted order, and symlinks that lead outside it."""
    real_root = root.resolve()
    files: list[str] = []
    outside: list[str] = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            if name.startswith(".") or not is_hdf5_name(Path(name)):
                continue
            full = Path(dirpath) / name
            rel = full.relative_to(root).as_posix()
            if full.is_symlink() and not follow_symlinks:
                target = full.resolve()
                if target != real_root and real_root not in target.parents:
                    outside.append(rel)
                    continue
            files.append(rel)
    return files, outside


def _refs(rels: list[str], fmt: str) -> tuple[EpisodeRef, ...]:
    by_id: dict[str, str] = {}
    refs = []
    for rel in rels:
        eid = episode_id(rel)
        if eid in by_id:
            raise InputError(f"two episode files give the id {eid!r}: {by_id[eid]} and {rel}",
                             hint="rename one of them; ids must be unique")
        by_id[eid] = rel
        refs.append(EpisodeRef(eid, rel, None, fmt))
    return tuple(sorted(refs, key=lambda r: r.id))


def open_input(path: Path, input_format: str = "auto", *, follow_symlinks: bool = False) -> Input:
    from democli.version import is_version, read_manifest

    if input_format != "auto" and input_format not in READERS:
        raise UsageError(f"unknown input format {input_format!r}; choose auto or one of: "
                         f"{', '.join(sorted(READERS))}")
    if not path.exists():
        raise UsageError(f"{path}: no such file or folder")
    if path.is_dir() and is_version(path):
        manifest = read_manifest(path)
        refs = tuple(EpisodeRef(e["id"], e["source"]["path"], e["source"].get("locator"),
                                e.get("format", "canonical")) for e in manifest["episodes"])
        return Input(path, "version", refs, manifest)

    if path.is_file():
        if not is_hdf5_name(path):
            raise InputError(f"{path}: not an episode file (expected .h5 or .hdf5)")
        files, outside, root = [path.name], [], path.parent
    else:
        root = path
        files, outside = _walk(path, follow_symlinks)
    foreign = describe_foreign(path, [root / f for f in files])
    if foreign and input_format == "auto":
        raise InputError(f"{path}: found {foreign}; democli reads only the canonical HDF5 layout so far",
                         hint="see the README for the canonical layout")
    if not files:
        raise InputError(f"{path}: no episode files found (looked for *.h5 and *.hdf5)",
                         hint="point democli at the folder that holds the episode files")
    return Input(root, "canonical", _refs(files, "canonical"), None, tuple(outside))
