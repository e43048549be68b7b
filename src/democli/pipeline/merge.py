"""merge: several versions with one contract (or mapped onto it) into one version, ids namespaced."""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from democli.checks import emit
from democli.errors import UsageError
from democli.executors import Failure
from democli.pipeline import (
    Removal,
    RunOptions,
    VersionPlan,
    check_output,
    failed,
    read_failures,
    removed_sidecar,
    require_version,
    resolve_contract,
    run_map,
    stage_report,
    write_version,
)
from democli.stages import dedup as dedup_stage
from democli.stages.merge import RenameContext, differences, mapped_contract, read_map, rename_episode
from democli.version import read_sidecar, scratch_folder

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,31}$")


@dataclass
class MergeResult:
    report: dict[str, Any]
    removed: list[dict[str, Any]]
    out: Path | None = None
    cleaned: list[Path] = field(default_factory=list)

    @property
    def episodes(self) -> int:
        return int(self.report["merge"]["episodes"])


@dataclass
class _Source:
    name: str
    path: Path
    inp: Any
    resolved: Any
    mapping: dict[str, dict[str, str]] | None


def _names(inputs: list[Path], names: str | None) -> list[str]:
    if names is not None:
        out = [n.strip() for n in names.split(",")]
        if len(out) != len(inputs):
            raise UsageError(f"--names gives {len(out)} names for {len(inputs)} inputs", hint="one name per input")
    else:
        out = [re.sub(r"[^A-Za-z0-9_-]", "_", Path(os.path.abspath(p)).name)[:32] or "source" for p in inputs]
    for n in out:
        if not NAME.match(n) or "__" in n:
            raise UsageError(
                f"source name {n!r} cannot prefix episode ids",
                hint="--names a,b: letters, digits, '-' and '_' (no '__'), at most 32",
            )
    if len(set(out)) != len(out):
        raise UsageError(
            f"two inputs have the name {sorted(n for n in out if out.count(n) > 1)[0]!r}",
            hint="name them with --names a,b",
        )
    return out


def _maps(maps: list[str], names: list[str]) -> dict[str, Path]:
    """--map NAME=FILE, or FILE whose stem is a source's name (B.yaml maps source B)."""
    out: dict[str, Path] = {}
    for given in maps:
        name, _, file = given.partition("=") if "=" in given else (Path(given).stem, "", given)
        if name not in names:
            raise UsageError(
                f"--map {given}: no input is named {name!r} (inputs: {', '.join(names)})",
                hint="give --map NAME=FILE with NAME one of the inputs' names",
            )
        if name == names[0]:
            raise UsageError(
                f"--map {given}: {name} is the first input, whose names the merge keeps",
                hint="map the other inputs onto the first",
            )
        out[name] = Path(file)
    return out


def merge(
    inputs: list[Path],
    *,
    out: Path | None = None,
    names: str | None = None,
    maps: tuple[str, ...] = (),
    drop_duplicates: bool = False,
    name: str | None = None,
    run: RunOptions | None = None,
) -> MergeResult:
    """Merge version folders into one: the first's contract, every other's equal to it (after its
    --map), ids ``<source>__<id>``, exact duplicates across sources Q304 (dropped when asked)."""
    run = run or RunOptions()
    if len(inputs) < 2:
        raise UsageError("merge needs at least two versions", hint="democli merge A B -o OUT")
    labels = _names(list(inputs), names)
    mapping_files = _maps(list(maps), labels)
    sources: list[_Source] = []
    from democli.formats import open_input

    for label, path in zip(labels, inputs):
        check_output(path, out)
        inp = open_input(Path(path), "auto", follow_symlinks=run.follow_symlinks)
        require_version(inp, "merge")
        resolved = resolve_contract(inp, None, False, Path(path))
        mapping = read_map(mapping_files[label]) if label in mapping_files else None
        sources.append(_Source(label, Path(path), inp, resolved, mapping))
    first = sources[0]
    base = yaml.safe_load(first.resolved.text)
    for s in sources[1:]:
        doc = yaml.safe_load(s.resolved.text)
        if s.mapping:
            unknown = sorted(set(s.mapping["keys"]) - set(doc.get("observations", {})) - set(doc.get("actions", {})))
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

    # Exact duplicates across sources (dedup's exact fingerprint); the earlier source's copy stays.
    seen: dict[str, str] = {}
    findings, removed = [], []
    scratch = scratch_folder(out, "merge") if out is not None else None
    try:
        episodes, files, sidecars = [], {}, {}
        per_source = {}
        for s in sources:
            ctx = dedup_stage.FingerprintContext(str(s.inp.root), 0.01)
            prints = run_map(dedup_stage.fingerprint, ctx, list(s.inp.refs), run, failed)
            findings += read_failures(
                [{**p, "id": f"{s.name}__{p['id']}"} for p in prints if p.get("error")], "not compared for duplicates"
            )
            dropped = set()
            for p in prints:
                if p.get("error"):
                    continue
                new_id = f"{s.name}__{p['id']}"
                twin = seen.get(p["hash"])
                if twin is not None and twin.split("__", 1)[0] != s.name:
                    findings.append(
                        emit("Q304", f"exact duplicate of {twin} (source {twin.split('__', 1)[0]})", episode=new_id)
                    )
                    if drop_duplicates:
                        dropped.add(p["id"])
                        removed.append(
                            Removal(
                                new_id, "duplicate", f"exact duplicate of {twin}", ("Q304",), kept=twin, distance=0.0
                            ).to_dict()
                        )
                else:
                    seen.setdefault(p["hash"], new_id)
            per_source[s.name] = dropped
            if out is None:
                continue
            kept_entries = [e for e in s.inp.version["episodes"] if e["id"] not in dropped]
            renamed = {}
            if s.mapping and s.mapping["keys"]:
                refs = {r.id: r for r in s.inp.refs}
                items = [(refs[e["id"]], f"{s.name}__{e['id']}") for e in kept_entries]
                rctx = RenameContext(str(s.inp.root), tuple(sorted(s.mapping["keys"].items())), str(scratch))
                renamed = {r["id"]: r["file"] for r in run_map(rename_episode, rctx, items, run, _rename_failed)}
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
        removed.sort(key=lambda r: r["episode"])
        findings.sort(key=lambda f: (f["episode"] or "", f["code"]))
        total = sum(len(s.inp.version["episodes"]) for s in sources)
        section = {
            "sources": [
                {"name": s.name, "episodes": len(s.inp.version["episodes"]), "mapped": s.mapping or None}
                for s in sources
            ],
            "episodes": total - len(removed),
            "duplicates": sum(1 for f in findings if f["code"] == "Q304"),
            "dropped": len(removed),
        }
        report = stage_report("merge", first.resolved.contract, total, findings, run, merge=section)
        result = MergeResult(report, removed)
        if out is not None:
            result.out = Path(out)
            sidecars["reports/merge.json"] = report
            sidecars["removed.json"] = removed_sidecar("merge", removed)
            options = {
                "sources": [{"name": s.name, "map": s.mapping} for s in sources],
                "drop_duplicates": drop_duplicates,
            }
            plan = VersionPlan(
                "merge", options, name or first.inp.version["name"], first.resolved, episodes, files, sidecars, None
            )
            result.cleaned = write_version(Path(out), plan, run.force)
        return result
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


def _rename_failed(item: Any, failure: Failure) -> dict[str, Any]:
    from democli.errors import InputError

    ref = item[0]
    raise InputError(
        f"rewriting episode {ref.id} with its keys renamed failed: {failure.message} ({failure.kind})",
        hint="check it with democli validate; nothing was written",
    )
