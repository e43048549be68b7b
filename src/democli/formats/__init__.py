"""Readers, registered by format name, and the one function that opens an input.

An input is a raw folder, a single episode file, a foreign dataset (robomimic file, LeRobot
folder, RLDS folder) or a version folder (dataset.json); each gives a sorted list of
EpisodeRef, a way to open one, and the format-level facts its reader gathered (declared
totals, declared files, shard lengths) for the F2xx rules. Readers are chosen by
``--input-format`` or detected (``auto``).

One module per format; a format with more than one concern is a package of modules by concern
(``lerobot/``: paths, meta, parquet, episode, facts), whose ``__init__`` lists the input and
registers the reader.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from democli.errors import InputError, UsageError
from democli.formats.detect import classify_hdf5, describe_foreign, detect_folder, is_hdf5_name
from democli.formats.episode import Episode, EpisodeRef


@dataclass(frozen=True)
class Listing:
    """What a reader found in an input: episodes, files that must travel with them, facts."""

    refs: tuple[EpisodeRef, ...]
    support: tuple[str, ...] = ()  # metadata files (relative to root) a version must carry along
    facts: dict[str, Any] | None = None  # format-level facts for checks/format_level.py
    root: Path | None = None  # the dataset's own root when it differs from the input path
    # (episode id, file) for each episode left out because a file it is read from is a symbolic
    # link leading outside the input (safepath.walk_files): reported as F108, never read
    outside_links: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class Reader:
    name: str
    open: Callable[[Path, EpisodeRef], Episode]
    list: Callable[[Path, bool], Listing] | None = None  # (input path, IN is one file) -> Listing
    unit: str = "episode"  # "source": episodes of one source file are read together (TFRecord shards)
    # Consecutive episodes of one file grouped into a map unit (a LeRobot v3.0 data file's row-group
    # window): a worker decodes what they share once, and two workers do not both decode it.
    runs: Callable[[Path, list[EpisodeRef]], list[tuple[EpisodeRef, ...]]] | None = None
    open_many: Callable[[Path, list[EpisodeRef]], Iterator[Episode]] | None = None
    # Files beside the episode's source that its values are read from too (a LeRobot episode's
    # videos): a result cached for the episode is keyed on them as well.
    companions: Callable[[Path, EpisodeRef], list[str]] | None = None
    # Open presenting only the arrays under some top-level groups (("actions",)), without the
    # metadata: for a stage that reads nothing else. Readers without it open the whole episode.
    open_groups: Callable[[Path, EpisodeRef, tuple[str, ...]], Episode] | None = None


READERS: dict[str, Reader] = {}


def register_reader(reader: Reader) -> None:
    if reader.name in READERS:
        raise ValueError(f"reader {reader.name!r} registered twice")
    READERS[reader.name] = reader


def _register_builtin() -> None:
    from democli.formats import aloha, diffusion_policy, grouped, lerobot, rlds, robomimic

    from democli.formats.detect import open_unknown

    register_reader(
        Reader("canonical", grouped.open_canonical_or_variant, open_groups=grouped.open_canonical_or_variant)
    )
    register_reader(Reader("unknown", open_unknown))  # never chosen by name: detection only
    for module in (grouped, robomimic, aloha, lerobot, rlds, diffusion_policy):
        register_reader(module.READER)


FORMAT_NAMES = ("canonical", "grouped", "robomimic", "aloha", "lerobot", "rlds", "diffusion-policy")
FOLDER_FORMATS = ("lerobot", "rlds", "diffusion-policy")  # a dataset folder, not a set of episode files

_register_builtin()


@dataclass(frozen=True)
class Input:
    """An opened input: where episodes live, their refs sorted by id, and what was set aside."""

    root: Path
    format: str
    refs: tuple[EpisodeRef, ...]
    manifest: dict[str, Any] | None = None
    # (episode id, file) per episode whose file is a symbolic link leading out of the input, not followed
    outside_links: tuple[tuple[str, str], ...] = field(default=())
    facts: dict | None = None  # format-level facts (LeRobot info.json totals, RLDS shard lengths, ...)
    support: tuple[str, ...] = ()  # metadata files carried into a version under sources/

    @property
    def version(self) -> dict[str, Any]:
        """The manifest of a version folder (a stage that writes a version has checked it is one)."""
        if self.manifest is None:
            raise UsageError(
                f"{self.root} has no dataset.json: it is not a version folder",
                hint=f"make one first: democli validate {self.root} -o VERSION",
            )
        return self.manifest

    def open(self, ref: EpisodeRef, contract=None) -> Episode:
        return open_episode(self.root, ref, contract)


def open_episode(root: Path, ref: EpisodeRef, contract=None) -> Episode:
    """Open one episode; with a contract, its ``source:`` mappings and a derived clock apply."""
    episode = READERS[ref.format].open(Path(root), ref)
    if contract is None:
        return episode
    from democli.formats.mapping import bind

    return bind(episode, contract)


def open_groups(root: Path, ref: EpisodeRef, groups: tuple[str, ...]) -> Episode:
    """Open one episode for its arrays under ``groups`` only (Reader.open_groups), or whole when
    its reader cannot do less. No contract mapping applies."""
    reader = READERS[ref.format]
    if reader.open_groups is not None:
        return reader.open_groups(Path(root), ref, groups)
    return reader.open(Path(root), ref)


def companion_files(root: Path, ref: EpisodeRef) -> list[str]:
    """The episode's companion files (Reader.companions), relative to root; [] for most formats."""
    companions = READERS[ref.format].companions
    return companions(Path(root), ref) if companions is not None else []


def open_unit(root: Path, refs: list[EpisodeRef], contract=None) -> Iterator[Episode]:
    """Episodes of one map unit in order: one file, or all records of a TFRecord shard."""
    reader = READERS[refs[0].format]
    if reader.open_many is not None:
        episodes: Iterable[Episode] = reader.open_many(Path(root), refs)
    else:
        episodes = (reader.open(Path(root), ref) for ref in refs)
    if contract is None:
        yield from episodes
        return
    from democli.formats.mapping import bind

    for episode in episodes:
        yield bind(episode, contract)


def units(refs: Iterable[EpisodeRef], root: Path | None = None) -> list[tuple[EpisodeRef, ...]]:
    """Group refs into map units, in the order of refs: a shard's episodes together when its reader
    cannot seek; with ``root``, consecutive episodes of one file in the runs their reader cuts
    (``Reader.runs``); every other episode alone."""
    groups: dict[tuple, list[EpisodeRef]] = {}
    out: list[tuple[EpisodeRef, ...]] = []
    run: list[EpisodeRef] = []
    for ref in refs:
        reader = READERS[ref.format]
        if root is not None and reader.runs is not None and ref.locator is not None:
            if run and (run[-1].format, run[-1].path) != (ref.format, ref.path):
                out.extend(_runs(root, run))
                run = []
            run.append(ref)
            continue
        if run:
            out.extend(_runs(root, run))
            run = []
        key = (ref.format, ref.path) if reader.unit == "source" else (ref.format, ref.path, ref.id)
        if key not in groups:
            groups[key] = []
            out.append(())  # its place, filled below
        groups[key].append(ref)
    if run:
        out.extend(_runs(root, run))
    filled = iter(tuple(g) for g in groups.values())
    return [u if u else next(filled) for u in out]


def _runs(root: Path | None, refs: list[EpisodeRef]) -> list[tuple[EpisodeRef, ...]]:
    runs = READERS[refs[0].format].runs
    assert root is not None and runs is not None
    return runs(Path(root), refs)


def episode_id(rel: str) -> str:
    """DESIGN §3: the path relative to IN without its extension, '/' replaced by '__'."""
    stem = rel.rsplit(".", 1)[0] if "." in rel.rsplit("/", 1)[-1] else rel
    return stem.replace("/", "__")


def unique(refs: Iterable[EpisodeRef]) -> tuple[EpisodeRef, ...]:
    """Refs sorted by id; two episodes with one id are an error (DESIGN §3)."""
    by_id: dict[str, EpisodeRef] = {}
    for ref in refs:
        if ref.id in by_id:
            other = by_id[ref.id]
            where = (
                f"{other.path} and {ref.path}"
                if other.locator is None and ref.locator is None
                else f"{other.path} {other.locator or ''} and {ref.path} {ref.locator or ''}"
            )
            what = "episode files" if other.locator is None and ref.locator is None else "episodes"
            raise InputError(
                f"two {what} give the id {ref.id!r}: {where}", hint="rename one of them; ids must be unique"
            )
        by_id[ref.id] = ref
    return tuple(sorted(by_id.values(), key=lambda r: r.id))


def _walk(root: Path, follow_symlinks: bool) -> tuple[list[str], list[tuple[str, str]]]:
    """Episode files below root in sorted order, and (id, file) of those that are symbolic links
    leading outside it (safepath.walk_files, the listing every format shares)."""
    from democli.safepath import walk_files

    files, outside = walk_files(root)
    files = [rel for rel in files if is_hdf5_name(Path(rel))]
    outside = [rel for rel in outside if is_hdf5_name(Path(rel)) and not (root / rel).is_dir()]
    if follow_symlinks:
        return sorted(files + outside), []
    return files, [(episode_id(rel), rel) for rel in outside]


# HDF5 layouts each file reader handles; a folder of files may mix the per-episode variants.
HDF5_FORMATS = {
    "canonical": "canonical",
    "actions-dataset": "canonical",
    "aloha": "aloha",
    "grouped": "grouped",
    "robomimic": "robomimic",
}


def _classify(root: Path, files: list[str]) -> dict[str, str]:
    """Each file's layout. A sample decides first: when it holds only per-episode files the
    canonical reader takes (canonical or the seeds' variant), the rest are not opened here."""
    from democli.formats.detect import SAMPLE_FILES

    sample = {rel: classify_hdf5(root / rel) for rel in files[:SAMPLE_FILES]}
    if len(files) <= SAMPLE_FILES or any(k not in ("canonical", "actions-dataset") for k in sample.values()):
        return {rel: sample.get(rel) or classify_hdf5(root / rel) for rel in files}
    return {rel: sample.get(rel, "canonical") for rel in files}


def _version_format(root: Path, rel: str, locator: str | None, cache: dict[str, str]) -> str:
    """The reader of a manifest entry: canonical files under episodes/, else what sources/ holds."""
    if not rel.startswith("sources/"):
        return "canonical"
    if "sources" not in cache:
        cache["sources"] = detect_folder(root / "sources") or ""
    if cache["sources"]:
        return cache["sources"]
    if rel not in cache:
        cache[rel] = HDF5_FORMATS.get(classify_hdf5(root / rel), "canonical")
    return cache[rel]


def open_input(path: Path, input_format: str = "auto", *, follow_symlinks: bool = False) -> Input:
    from democli.version import is_version, read_manifest

    if input_format != "auto" and (input_format not in READERS or input_format == "unknown"):
        raise UsageError(f"unknown input format {input_format!r}; choose auto or one of: {', '.join(FORMAT_NAMES)}")
    if not path.exists():
        raise UsageError(f"{path}: no such file or folder")
    if path.is_dir() and is_version(path):
        manifest = read_manifest(path)
        cache: dict[str, str] = {}
        refs = tuple(
            EpisodeRef(
                e["id"],
                e["source"]["path"],
                e["source"].get("locator"),
                e.get("format") or _version_format(path, e["source"]["path"], e["source"].get("locator"), cache),
            )
            for e in manifest["episodes"]
        )
        facts = None
        if cache.get("sources"):
            listing = READERS[cache["sources"]].list(path / "sources", False)
            facts = listing.facts
        return Input(path, "version", refs, manifest, facts=facts)

    fmt = input_format
    if path.is_dir():
        folder_format = detect_folder(path)
        if fmt == "auto" and folder_format:
            fmt = folder_format
        if fmt in FOLDER_FORMATS:
            listing = READERS[fmt].list(path, False)
            root = listing.root or path
            return Input(root, fmt, listing.refs, None, listing.outside_links, listing.facts, listing.support)

    if fmt in FOLDER_FORMATS:
        raise UsageError(f"--input-format {fmt} needs the dataset folder, not {path}")
    if path.is_file():
        if not is_hdf5_name(path):
            raise InputError(f"{path}: not an episode file (expected .h5 or .hdf5)")
        files, outside, root = [path.name], [], path.parent
    else:
        root = path
        files, outside = _walk(path, follow_symlinks)
    if not files:
        raise InputError(
            f"{path}: no episode files found (looked for *.h5 and *.hdf5)",
            hint="point democli at the folder that holds the episode files",
        )
    kinds = _classify(root, files)
    if fmt == "auto":
        foreign = describe_foreign(path, [root / f for f, k in kinds.items() if k not in HDF5_FORMATS])
        if foreign and not any(k in HDF5_FORMATS for k in kinds.values()):
            from democli.formats.detect import DESCRIPTIONS, UNKNOWN_HINT

            known = any(k in DESCRIPTIONS for k in kinds.values())
            raise InputError(
                f"{path}: found {foreign}; democli cannot read this layout",
                hint="see docs/readers.md for the layouts democli reads" if known else UNKNOWN_HINT,
            )
    refs: list[EpisodeRef] = []
    facts: dict = {}
    one_file = path.is_file()
    chosen = set()
    for rel, kind in kinds.items():
        reader_name = fmt if fmt != "auto" else HDF5_FORMATS.get(kind)
        if reader_name is None:
            continue  # unknown or unreadable files go to the canonical reader, which reports F101
        chosen.add(reader_name)
        reader = READERS[reader_name]
        if reader.list is None:
            refs.append(EpisodeRef(episode_id(rel), rel, None, reader_name))
        else:
            listing = reader.list(root / rel, one_file)
            prefix = "" if one_file else episode_id(rel) + "__"
            for r in listing.refs:
                refs.append(EpisodeRef(prefix + r.id, rel, r.locator, reader_name))
            if listing.facts:
                facts.setdefault("files", {})[rel] = listing.facts
    for rel, kind in kinds.items():
        if fmt == "auto" and kind not in HDF5_FORMATS:  # unreadable: the canonical reader reports why
            refs.append(EpisodeRef(episode_id(rel), rel, None, "unknown" if kind == "unknown" else "canonical"))
    if fmt == "auto":
        fmt = "+".join(sorted(chosen)) if chosen else "canonical"
    if facts:
        facts["format"] = "hdf5"
    return Input(root, fmt, unique(refs), None, tuple(outside), facts or None)
