"""merge: the key and camera map of a source, the contract comparison, the episode rewrite
that renames keys (docs/merge.md), and the stage (``MergeStage``) on the runner.

A map file (YAML) renames one source's names into the first source's:

    keys: {image_front: image_external}    # observation or action keys
    cameras: {front: external}

``mapped_contract`` applies it to a contract's fields; ``differences`` names every field where
two contracts disagree; ``rename_episode`` runs in a worker and writes the episode with its
keys renamed as a new canonical file. ``MergeStage`` takes the other versions as the runner's
``more_inputs``: it fingerprints every source's episodes (dedup's exact fingerprint) through
``setup.read``, so a failed one is the runner's F106, and plans the merged version.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import yaml

from democli.errors import InputError, UsageError
from democli.executors import Failure
from democli.formats import READERS
from democli.formats.episode import EpisodeRef
from democli.stages.base import Opened, Outcome, Removal, Setup, Stage, StageResult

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


def _rename_failed(item: Any, failure: Failure) -> dict[str, Any]:
    ref = item[0]
    raise InputError(
        f"rewriting episode {ref.id} with its keys renamed failed: {failure.message} ({failure.kind})",
        hint="check it with democli validate; nothing was written",
    )


@dataclass
class MergeResult(StageResult):
    report: dict[str, Any]
    removed: list[dict[str, Any]]
    out: Path | None = None
    cleaned: list[Path] = field(default_factory=list)


@dataclass
class Source:
    name: str
    opened: Opened
    mapping: dict[str, dict[str, str]] | None

    @property
    def inp(self) -> Any:
        return self.opened.inp


@dataclass(frozen=True)
class _Unread:
    """A source's worker failure as its result, under the episode's merged id (F106 names it)."""

    name: str

    def __call__(self, ref: EpisodeRef, failure: Failure) -> dict[str, Any]:
        return {"id": f"{self.name}__{ref.id}", "error": failure.message, "kind": failure.kind}


class MergeStage(Stage[MergeResult]):
    """merge on the runner: IN and ``more_inputs`` are the sources; ``prepare`` checks that every one
    is a version of one-episode files whose contract equals the first's (after its --map); ``reduce``
    fingerprints each source's episodes, finds exact duplicates across sources (Q304), rewrites a
    mapped source's episodes with their keys renamed and plans the merged version, which has no
    parent and carries no sidecar but the renamed annotations."""

    name = "merge"
    version_always = True
    removes = True
    descends = False
    unread = "not compared for duplicates"
    map = None  # every source is mapped in reduce, through setup.read

    def __init__(self, labels: list[str], maps: dict[str, Path], *, drop_duplicates: bool, name: str | None) -> None:
        self.labels, self.maps = labels, maps
        self.drop_duplicates, self.version_name = drop_duplicates, name
        self.sources: list[Source] = []
        self.scratch: Path | None = None

    def items(self, setup: Setup) -> list[Any] | None:
        return None

    def prepare(self, setup: Setup) -> None:
        for label, opened in zip(self.labels, setup.inputs):
            mapping = read_map(self.maps[label]) if label in self.maps else None
            self.sources.append(Source(label, opened, mapping))
        first = self.sources[0]
        base = yaml.safe_load(first.opened.resolved.text)
        for s in self.sources[1:]:
            doc = yaml.safe_load(s.opened.resolved.text)
            if s.mapping:
                unknown = sorted(
                    set(s.mapping["keys"]) - set(doc.get("observations", {})) - set(doc.get("actions", {}))
                )
                if unknown:
                    raise UsageError(f"--map for {s.name}: no key {unknown[0]!r} in its contract")
                doc = mapped_contract(doc, s.mapping)
            diffs = differences(base, doc)
            if diffs:
                lines = "; ".join(
                    f"{f}: {first.name} has {json.dumps(a, default=str)}, {s.name} has {json.dumps(b, default=str)}"
                    for f, a, b in diffs[:5]
                )
                more = f" and {len(diffs) - 5} more" if len(diffs) > 5 else ""
                rate = any(f == "control_hz" for f, _, _ in diffs)
                raise UsageError(
                    f"{s.name}'s contract differs from {first.name}'s: {lines}{more}; nothing was written",
                    hint="resample to one rate first (clean --repair resample)"
                    if rate
                    else "rename keys and cameras with --map NAME=FILE; other fields must agree",
                )
            for entry in s.inp.version["episodes"]:
                if entry["source"].get("locator") is not None:
                    raise UsageError(
                        f"{s.name}: episode {entry['id']} lives inside a multi-episode source "
                        f"({entry['source']['path']}); merge takes versions of one-episode files",
                        hint="export it to canonical episodes first",
                    )

    def reduce(self, setup: Setup, results: Iterable[dict[str, Any]]) -> Outcome:
        from democli.checks import emit
        from democli.stages import dedup as dedup_stage
        from democli.version import read_sidecar, scratch_folder

        assert setup.read is not None
        out = setup.out
        # Exact duplicates across sources (dedup's exact fingerprint); the earlier source's copy stays.
        seen: dict[str, str] = {}
        findings, removed = [], []
        self.scratch = scratch = scratch_folder(out, "merge") if out is not None else None
        episodes: list[dict[str, Any]] = []
        files: dict[str, Path] = {}
        sidecars: dict[str, Any] = {}
        for s in self.sources:
            ctx = dedup_stage.FingerprintContext(str(s.inp.root), 0.01)
            prints = list(setup.read(dedup_stage.fingerprint, ctx, list(s.inp.refs), _Unread(s.name)))
            dropped = set()
            for p in prints:
                if p.get("error") or p.get("skip"):  # unreadable (F106), or actions that cannot be compared
                    continue
                new_id = f"{s.name}__{p['id']}"
                twin = seen.get(p["hash"])
                if twin is not None and twin.split("__", 1)[0] != s.name:
                    findings.append(
                        emit("Q304", f"exact duplicate of {twin} (source {twin.split('__', 1)[0]})", episode=new_id)
                    )
                    if self.drop_duplicates:
                        dropped.add(p["id"])
                        removed.append(
                            Removal(
                                new_id, "duplicate", f"exact duplicate of {twin}", ("Q304",), kept=twin, distance=0.0
                            )
                        )
                else:
                    seen.setdefault(p["hash"], new_id)
            if scratch is None:
                continue
            kept_entries = [e for e in s.inp.version["episodes"] if e["id"] not in dropped]
            renamed = {}
            if s.mapping and s.mapping["keys"]:
                refs = {r.id: r for r in s.inp.refs}
                items = [(refs[e["id"]], f"{s.name}__{e['id']}") for e in kept_entries]
                rctx = RenameContext(str(s.inp.root), tuple(sorted(s.mapping["keys"].items())), str(scratch))
                renamed = {r["id"]: r["file"] for r in setup.map(rename_episode, rctx, items, _rename_failed)}
            for e in kept_entries:
                new_id = f"{s.name}__{e['id']}"
                rel = f"episodes/{new_id}.h5"
                if e["id"] in renamed:
                    f = renamed[e["id"]]
                    files[rel] = scratch / f["name"]
                    episodes.append(
                        {
                            "id": new_id,
                            "source": {"path": rel, "locator": None},
                            "hash": f["hash"],
                            "frames": f["frames"],
                            "bytes": f["bytes"],
                        }
                    )
                else:
                    files[rel] = s.inp.root / e["source"]["path"]
                    episodes.append({**e, "id": new_id, "source": {"path": rel, "locator": None}})
                note = s.inp.root / "annotations" / f"{e['id']}.json"
                if f"annotations/{e['id']}.json" in s.inp.manifest.get("sidecars", {}) and os.path.lexists(note):
                    doc = json.loads(read_sidecar(s.inp.root, f"annotations/{e['id']}.json"))
                    sidecars[f"annotations/{new_id}.json"] = {**doc, "episode": new_id}
        removed.sort(key=lambda r: r.episode)
        findings = sorted(findings + setup.unread, key=lambda f: (f["episode"] or "", f["code"]))
        total = sum(len(s.inp.version["episodes"]) for s in self.sources)
        section = {
            "sources": [
                {"name": s.name, "episodes": len(s.inp.version["episodes"]), "mapped": s.mapping or None}
                for s in self.sources
            ],
            "episodes": total - len(removed),
            "duplicates": sum(1 for f in findings if f["code"] == "Q304"),
            "dropped": len(removed),
        }
        options = {
            "sources": [{"name": s.name, "map": s.mapping} for s in self.sources],
            "drop_duplicates": self.drop_duplicates,
        }
        name = self.version_name or self.sources[0].inp.version["name"]
        return Outcome(
            total,
            findings,
            sections={"merge": section},
            removals=removed,
            sidecars=sidecars,
            options=options,
            episodes=episodes,
            files=files,
            name=name,
        )

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> MergeResult:
        return MergeResult(report, [r.to_dict() for r in outcome.removals])

    def close(self) -> None:
        if self.scratch is not None:
            shutil.rmtree(self.scratch, ignore_errors=True)
