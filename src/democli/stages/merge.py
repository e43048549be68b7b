"""merge: the key and camera map of a source, the contract comparison, and the episode rewrite
that renames keys (docs/merge.md).

A map file (YAML) renames one source's names into the first source's:

    keys: {image_front: image_external}    # observation or action keys
    cameras: {front: external}

``mapped_contract`` applies it to a contract's fields; ``differences`` names every field where
two contracts disagree; ``rename_episode`` runs in a worker and writes the episode with its
keys renamed as a new canonical file.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from democli.errors import UsageError
from democli.formats import READERS
from democli.formats.episode import EpisodeRef

MAP_LIMIT = 1 << 20  # a --map file renames keys and cameras: a few hundred bytes
IGNORED = ("contract", "version")  # a contract's own name and version: the merged version takes the first's


def read_map(path: Path) -> dict[str, dict[str, str]]:
    from democli.safepath import read_named_text

    hint = "a YAML file with keys: {old: new} and cameras: {old: new}"
    text = read_named_text(path, MAP_LIMIT, option="--map", hint=hint)  # a FIFO or /dev/zero: refused at once
    try:
        doc = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise UsageError(
            f"--map {path} cannot be read: {exc}", hint="a YAML file with keys: {old: new} and cameras: {old: new}"
        ) from None
    if not isinstance(doc, dict) or set(doc) - {"keys", "cameras"}:
        raise UsageError(
            f"--map {path}: only 'keys' and 'cameras' may be given, got {sorted(doc) if isinstance(doc, dict) else doc!r}",
            hint="keys: {old: new}, cameras: {old: new}",
        )
    out: dict[str, dict[str, str]] = {}
    for part in ("keys", "cameras"):
        value = doc.get(part) or {}
        if not isinstance(value, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in value.items()):
            raise UsageError(f"--map {path}: {part} must map names to names")
        if len(set(value.values())) != len(value):
            raise UsageError(f"--map {path}: {part} maps two names onto one")
        out[part] = dict(value)
    return out


def _rename_position(text: str, keys: dict[str, str]) -> str:
    m = re.match(r"^([A-Za-z0-9_./-]+)(\[.*\])?$", text)
    if not m:
        return text
    return keys.get(m.group(1), m.group(1)) + (m.group(2) or "")


def mapped_contract(doc: dict[str, Any], mapping: dict[str, dict[str, str]]) -> dict[str, Any]:
    """A contract's fields (as loaded from YAML) with the map's keys and cameras renamed wherever
    they are named: the key sections, a key's camera, quality.position, normalize.keys, export."""
    keys, cams = mapping.get("keys", {}), mapping.get("cameras", {})
    out = dict(doc)
    for group in ("observations", "actions"):
        if isinstance(doc.get(group), dict):
            section = {}
            for k, spec in doc[group].items():
                spec = dict(spec) if isinstance(spec, dict) else spec
                if isinstance(spec, dict) and spec.get("camera") in cams:
                    spec["camera"] = cams[spec["camera"]]
                section[keys.get(k, k)] = spec
            out[group] = section
    if isinstance(doc.get("cameras"), dict):
        out["cameras"] = {cams.get(k, k): v for k, v in doc["cameras"].items()}
    if isinstance(doc.get("quality"), dict) and isinstance(doc["quality"].get("position"), list):
        out["quality"] = {
            **doc["quality"],
            "position": [_rename_position(p, keys) if isinstance(p, str) else p for p in doc["quality"]["position"]],
        }
    if isinstance(doc.get("normalize"), dict) and isinstance(doc["normalize"].get("keys"), dict):
        out["normalize"] = {
            **doc["normalize"],
            "keys": {keys.get(k, k): v for k, v in doc["normalize"]["keys"].items()},
        }
    if isinstance(doc.get("export"), dict):
        export = dict(doc["export"])
        for part in ("state", "action"):
            if isinstance(export.get(part), list):
                export[part] = [keys.get(k, k) for k in export[part]]
        if isinstance(export.get("images"), dict):
            export["images"] = {keys.get(k, k): cams.get(v, v) for k, v in export["images"].items()}
        out["export"] = export
    return out


def differences(first: Any, other: Any, where: str = "") -> list[tuple[str, Any, Any]]:
    """(field, first's value, other's value) for every field where two contracts disagree."""
    if isinstance(first, dict) and isinstance(other, dict):
        out = []
        for k in sorted(set(first) | set(other), key=str):
            if not where and k in IGNORED:
                continue
            path = f"{where}.{k}" if where else str(k)
            if k not in first or k not in other:
                out.append((path, first.get(k, "(absent)"), other.get(k, "(absent)")))
            else:
                out += differences(first[k], other[k], path)
        return out
    return [] if first == other else [(where, first, other)]


@dataclass(frozen=True)
class RenameContext:
    root: str
    keys: tuple[tuple[str, str], ...]  # (old, new) observation / action key names
    scratch: str


def rename_episode(ctx: RenameContext, item: tuple[EpisodeRef, str]) -> dict[str, Any]:
    """Write one episode with its keys renamed under its new id: {"id", "file"}."""
    from democli.formats.writer import write_episode
    from democli.version import file_hash

    ref, new_id = item
    keys = dict(ctx.keys)
    with READERS[ref.format].open(Path(ctx.root), ref) as episode:
        arrays = {p: episode.read(p) for p in sorted(episode.arrays)}
        metadata = episode.metadata_raw
    groups: dict[str, dict[str, Any]] = {"observations": {}, "observation_timestamps": {}, "actions": {}, "steps": {}}
    raw: dict[str, list] = {}
    for path, value in arrays.items():
        parts = path.split("/")
        if len(parts) == 2 and parts[0] in groups:
            groups[parts[0]][keys.get(parts[1], parts[1])] = value
        elif len(parts) == 3 and parts[0] == "raw":
            raw.setdefault(parts[1], [None, None])[0 if parts[2] == "data" else 1] = value
    actions: Any = arrays["actions"] if "actions" in arrays else groups["actions"]
    target = Path(ctx.scratch) / f"{new_id}.h5"
    write_episode(
        target,
        timestamps=arrays["timestamps"],
        observations=groups["observations"],
        actions=actions,
        metadata=metadata,
        observation_timestamps=groups["observation_timestamps"] or None,
        raw={k: (v[0], v[1]) for k, v in raw.items() if v[0] is not None and v[1] is not None} or None,
        steps=groups["steps"] or None,
    )
    return {
        "id": ref.id,
        "new_id": new_id,
        "file": {
            "name": target.name,
            "hash": file_hash(target),
            "frames": int(len(arrays["timestamps"])),
            "bytes": target.stat().st_size,
        },
    }
