"""Lineage from manifests alone: the chain of versions back to the raw input, and diffs."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from democli.errors import InputError
from democli.version import MANIFEST, read_manifest, sha256_file

MAX_DEPTH = 1000  # a parent chain longer than this is a cycle


@dataclass(frozen=True)
class Step:
    path: Path
    manifest: dict[str, Any]
    parent_ok: bool | None  # does the parent's dataset.json still hash as recorded (None: no parent)

    @property
    def removed(self) -> list[dict[str, Any]]:
        f = self.path / "removed.json"
        return json.loads(f.read_text("utf-8"))["removed"] if f.is_file() else []


def lineage(version: Path) -> list[Step]:
    """The version, its parent, … back to the first version (made from raw data)."""
    steps: list[Step] = []
    current: Path | None = Path(version)
    seen: set[Path] = set()
    while current is not None:
        real = current.resolve()
        if real in seen or len(steps) > MAX_DEPTH:
            raise InputError(f"{current}: the parent chain loops back on itself")
        seen.add(real)
        manifest = read_manifest(current)
        parent = manifest.get("parent")
        nxt = None
        ok = None
        if parent:
            nxt = Path(os.path.normpath(current / parent["path"]))
            ok = (nxt / MANIFEST).is_file() and sha256_file(nxt / MANIFEST) == parent["sha256"]
            if not (nxt / MANIFEST).is_file():
                steps.append(Step(current, manifest, False))
                break
        steps.append(Step(current, manifest, ok))
        current = nxt
    return steps


def format_lineage(steps: list[Step]) -> str:
    lines = []
    for i, step in enumerate(steps):
        m = step.manifest
        stage = m["stage"]
        options = ", ".join(f"{k}={json.dumps(v)}" for k, v in sorted(stage["options"].items())) or "defaults"
        removed = step.removed
        note = f", removed {len(removed)}" if removed else ""
        lines.append(
            f"{'  ' * i}{step.path}: {stage['command']} ({options}) -> {len(m['episodes'])} episodes"
            f"{note}; contract {m['contract']['name']} {m['contract']['version']} "
            f"{m['contract']['sha256'][:12]}; democli {stage['democli']}"
        )
        if step.parent_ok is False:
            lines.append(f"{'  ' * (i + 1)}parent {m['parent']['path']} is missing or changed since")
    return "\n".join(lines)


def diff(a: Path, b: Path) -> dict[str, Any]:
    """Episodes added, removed (with the stage and reason found in B's lineage) and changed from A to B."""
    ma, mb = read_manifest(a), read_manifest(b)
    ea = {e["id"]: e for e in ma["episodes"]}
    eb = {e["id"]: e for e in mb["episodes"]}
    reasons: dict[str, dict[str, Any]] = {}
    for step in lineage(b):
        for r in step.removed:
            reasons.setdefault(
                r["episode"],
                {
                    "stage": step.manifest["stage"]["command"],
                    "reason": r["reason"],
                    "codes": r.get("codes", []),
                    "message": r.get("message", ""),
                },
            )
    removed = [{"episode": i, **reasons.get(i, {"stage": None, "reason": None})} for i in sorted(set(ea) - set(eb))]
    return {
        "added": sorted(set(eb) - set(ea)),
        "removed": removed,
        "changed": sorted(i for i in set(ea) & set(eb) if ea[i]["hash"] != eb[i]["hash"]),
        "unchanged": len([i for i in set(ea) & set(eb) if ea[i]["hash"] == eb[i]["hash"]]),
    }
