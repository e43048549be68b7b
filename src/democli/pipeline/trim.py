"""trim: cut idle stretches at each episode's ends (and, asked, inside it); with -o, write OUT."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from democli.report import REPORT_SCHEMA
from democli.errors import UsageError
from democli.formats import Input
from democli.pipeline import (
    ResolvedContract,
    RunOptions,
    VersionPlan,
    carried_sidecars,
    failed,
    open_stage,
    parent_ref,
    read_failures,
    removed_sidecar,
    run_map,
    stage_report,
    write_version,
)
from democli.stages.trim import TrimContext, trim_annotation, trim_episode
from democli.version import scratch_folder

DEFAULT_KEEP_PAUSE_S = 0.5


@dataclass
class TrimResult:
    report: dict[str, Any]
    out: Path | None = None
    cleaned: list[Path] = field(default_factory=list)

    @property
    def episodes(self) -> int:
        return int(self.report["episodes"]["checked"])


def trim(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    inside: bool = False,
    keep_pause_s: float | None = None,
    new_contract: bool = False,
    input_format: str = "auto",
    run: RunOptions | None = None,
) -> TrimResult:
    """Cut the idle head and tail of every episode (``inside``: also shorten inner idle stretches to
    ``keep_pause_s``); every stream cut alike, each cut in the report and trim.json."""
    run = run or RunOptions()
    if keep_pause_s is not None and not inside:
        raise UsageError("--keep-pause applies to --inside only", hint="add --inside to shorten inner pauses")
    keep = DEFAULT_KEEP_PAUSE_S if keep_pause_s is None else keep_pause_s
    if not (keep >= 0 and np.isfinite(keep)):
        raise UsageError(f"--keep-pause must be 0 or more seconds, got {keep:g}")
    inp, resolved = open_stage(
        "trim", input_path, out, contract=contract, new_contract=new_contract, run=run, input_format=input_format
    )
    scratch = scratch_folder(out, "trim") if out is not None else None
    try:
        ctx = TrimContext(str(inp.root), resolved.contract, inside, keep, str(scratch) if scratch else None)
        results = run_map(trim_episode, ctx, list(inp.refs), run, failed)
        findings = read_failures(results, "kept untrimmed")
        cuts = {
            r["id"]: {k: r[k] for k in ("frames_before", "frames_removed", "seconds_removed", "cuts", "note")}
            | ({"raw_removed": r["raw_removed"]} if r.get("raw_removed") else {})
            for r in results
            if not r.get("error")
        }
        section = {
            "inside": inside,
            "keep_pause_s": keep if inside else None,
            "frames_removed": sum(c["frames_removed"] for c in cuts.values()),
            "seconds_removed": round(sum(c["seconds_removed"] for c in cuts.values()), 4),
            "trimmed": sum(1 for c in cuts.values() if c["frames_removed"]),
            "episodes": {eid: c for eid, c in sorted(cuts.items()) if c["frames_removed"] or c["note"]},
        }
        report = stage_report("trim", resolved.contract, len(results), findings, run, trim=section)
        result = TrimResult(report)
        if out is not None and scratch is not None:
            result.out = Path(out)
            result.cleaned = _write(
                inp,
                Path(out),
                resolved,
                results,
                scratch,
                report,
                section,
                {"inside": inside, "keep_pause_s": keep if inside else None},
                run.force,
            )
        return result
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


def _write(
    inp: Input,
    out: Path,
    resolved: ResolvedContract,
    results: list[dict[str, Any]],
    scratch: Path,
    report: dict[str, Any],
    section: dict[str, Any],
    options: dict[str, Any],
    force: bool,
) -> list[Path]:
    entries = {e["id"]: e for e in inp.version["episodes"]}
    by_id = {r["id"]: r for r in results}
    episodes, files = [], {}
    sidecars: dict[str, Any] = dict(carried_sidecars(inp))
    for eid, entry in sorted(entries.items()):
        r = by_id.get(eid, {})
        new = r.get("file")
        if new is None:
            files[entry["source"]["path"]] = inp.root / entry["source"]["path"]
            episodes.append(entry)
            continue
        rel = f"episodes/{eid}.h5"
        files[rel] = scratch / new["name"]
        episodes.append(
            {
                "id": eid,
                "source": {"path": rel, "locator": None},
                "hash": new["hash"],
                "frames": new["frames"],
                "bytes": new["bytes"],
            }
        )
        note = f"annotations/{eid}.json"
        if note in sidecars:  # its segments follow the frames
            doc = json.loads(sidecars[note])
            sidecars[note] = trim_annotation(doc, np.asarray(r["kept"], dtype=bool))
    for rel in ("stats.json",):  # statistics of the untrimmed frames no longer describe this version
        sidecars.pop(rel, None)
    sidecars["reports/trim.json"] = report
    sidecars["trim.json"] = {
        "schema": REPORT_SCHEMA,
        "stage": "trim",
        "inside": section["inside"],
        "keep_pause_s": section["keep_pause_s"],
        "episodes": section["episodes"],
    }
    sidecars["removed.json"] = removed_sidecar("trim", [])
    plan = VersionPlan("trim", options, inp.version["name"], resolved, episodes, files, sidecars, parent_ref(inp, out))
    return write_version(out, plan, force)
