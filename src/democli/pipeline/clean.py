"""clean: drop episodes whose findings reach --drop-on, apply the opt-in repairs, write OUT."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from democli import __version__
from democli.errors import UsageError
from democli.executors import Failure
from democli.formats import Input
from democli.formats.episode import EpisodeRef
from democli.pipeline import (
    ResolvedContract,
    Removal,
    RunOptions,
    VersionPlan,
    carried_sidecars,
    open_stage,
    parent_ref,
    removed_sidecar,
    run_map,
    selection,
    stage_report,
    write_version,
)
from democli.stages.clean import DATASET_DEFAULT, DATASET_POLICY, REPAIRS, RepairContext, drop_decision, repair_episode
from democli.version import read_sidecar, scratch_folder, sha256_file

DROP_ON = ("error", "warning")


@dataclass
class CleanResult:
    report: dict[str, Any]
    removed: list[dict[str, Any]]
    out: Path | None
    checks: str  # "reused": IN's reports/validate.json; "rerun": checked again
    cleaned: list[Path] = field(default_factory=list)

    @property
    def episodes(self) -> int:
        return int(self.report["episodes"]["checked"]) - len(self.removed)


def parse_repairs(text: str | None) -> tuple[str, ...]:
    if not text:
        return ()
    out: list[str] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if part not in REPAIRS:
            raise UsageError(f"--repair: unknown repair {part!r}; choose from {', '.join(REPAIRS)}")
        out.append(part)
    return tuple(sorted(set(out)))


def _stored_report(inp: Input, contract_sha: str) -> dict[str, Any] | None:
    """IN's validate report when it still describes IN: same contract, democli and episodes."""
    if inp.manifest is None:
        return None
    path = inp.root / "reports" / "validate.json"
    recorded = inp.manifest.get("sidecars", {}).get("reports/validate.json")
    if not path.is_file() or recorded is None or sha256_file(path) != recorded:
        return None
    try:
        report: dict[str, Any] = json.loads(read_sidecar(inp.root, "reports/validate.json"))
    except ValueError:
        return None
    ids = {e["id"] for e in inp.version["episodes"]}
    named = {f["episode"] for f in report.get("findings", []) if f.get("episode") is not None}
    if (
        report.get("contract", {}).get("sha256") != contract_sha
        or report.get("democli") != __version__
        or report.get("episodes", {}).get("checked") != len(ids)
        or not named <= ids
    ):
        return None
    return report


def clean(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    drop_on: str = "error",
    repairs: tuple[str, ...] = (),
    input_format: str = "auto",
    new_contract: bool = False,
    max_bridge_s: float | None = None,
    run: RunOptions | None = None,
) -> CleanResult:
    """Drop episodes with findings at or above ``drop_on``; repair the rest as asked."""
    from democli.pipeline.validate import validate

    run = run or RunOptions()
    if drop_on not in DROP_ON:
        raise UsageError(f"--drop-on must be one of {', '.join(DROP_ON)}; got {drop_on!r}")
    repairs = tuple(sorted(set(repairs)))
    if max_bridge_s is not None and not max_bridge_s > 0:
        raise UsageError(f"--max-bridge must be a positive number of seconds, got {max_bridge_s:g}")
    for r in repairs:
        if r not in REPAIRS:
            raise UsageError(f"--repair: unknown repair {r!r}; choose from {', '.join(REPAIRS)}")
    inp, resolved = open_stage(
        "clean", input_path, out, contract=contract, new_contract=new_contract, run=run, input_format=input_format
    )
    report = _stored_report(inp, resolved.contract.sha256)
    checks = "reused"
    if report is None:
        checks = "rerun"
        # validate reports a raw folder's links that lead outside it (F108), as clean must.
        report = validate(
            Path(input_path),
            contract=contract,
            input_format=input_format,
            follow_symlinks=run.follow_symlinks,
            new_contract=new_contract,
            run=run,
        ).report

    frames = {e["id"]: e["frames"] for e in inp.version["episodes"]} if inp.manifest else {}
    by_episode: dict[str, list[dict[str, Any]]] = {}
    report = {**report, "findings": selection(resolved.contract, run).keep(report["findings"])}
    for f in report["findings"]:
        if f.get("episode") is not None:
            by_episode.setdefault(f["episode"], []).append(f)
    removed: list[dict[str, Any]] = []
    keep: list[EpisodeRef] = []
    for ref in inp.refs:
        decision = drop_decision(by_episode.get(ref.id, []), drop_on, repairs, frames.get(ref.id))
        if decision is None:
            keep.append(ref)
        else:
            removed.append(_removal(ref.id, *decision))

    scratch = scratch_folder(out, "clean") if out is not None and repairs else None
    try:
        repaired: dict[str, dict[str, Any]] = {}
        if repairs and keep:
            ctx = RepairContext(
                str(inp.root), resolved.contract, repairs, str(scratch) if scratch else None, max_bridge_s
            )
            results = run_map(repair_episode, ctx, keep, run, _failure)
            for res in sorted(results, key=lambda x: str(x["id"])):
                if res["drop"] is not None:
                    removed.append(_removal(res["id"], res["drop"]["codes"], res["drop"]["message"]))
                elif res["repairs"] or res["file"]:
                    repaired[res["id"]] = res
        removed.sort(key=lambda r: r["episode"])
        gone = {r["episode"] for r in removed}
        clean_report = _clean_report(report, resolved, removed, repaired, drop_on, repairs, checks, run)
        result = CleanResult(clean_report, removed, None, checks)
        if out is not None:
            result.out = Path(out)
            result.cleaned = _write(
                inp,
                Path(out),
                resolved,
                [r for r in keep if r.id not in gone],
                repaired,
                scratch,
                clean_report,
                removed,
                {"drop_on": drop_on, "repair": list(repairs), "max_bridge_s": max_bridge_s},
                run.force,
            )
        return result
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


def _failure(ref: EpisodeRef, failure: Failure) -> dict[str, Any]:
    return {
        "id": ref.id,
        "repairs": {},
        "file": None,
        "drop": {
            "codes": ["F106"],
            "message": f"F106: repairing {ref.path} failed: {failure.message} ({failure.kind})",
        },
    }


def _removal(episode: str, codes: list[str], message: str) -> dict[str, Any]:
    return Removal(episode, "finding", message, tuple(codes)).to_dict()


def _clean_report(
    report: dict[str, Any],
    resolved: ResolvedContract,
    removed: list[dict[str, Any]],
    repaired: dict[str, dict[str, Any]],
    drop_on: str,
    repairs: tuple[str, ...],
    checks: str,
    run: RunOptions,
) -> dict[str, Any]:
    return stage_report(
        "clean",
        resolved.contract,
        report["episodes"]["checked"],
        report["findings"],
        run,
        checks=checks,
        drop_on=drop_on,
        repair=list(repairs),
        removed=[{"episode": r["episode"], "codes": r["codes"]} for r in removed],
        dataset_errors=[
            {"code": f["code"], "key": f["key"], "action": DATASET_POLICY.get(f["code"], DATASET_DEFAULT)}
            for f in report["findings"]
            if f.get("episode") is None and f["severity"] == "error"
        ],
        repaired={eid: r["repairs"] for eid, r in sorted(repaired.items()) if r["repairs"]},
        clock=_clock_summary(repaired, removed),
    )


def _clock_summary(repaired: dict[str, dict[str, Any]], removed: list[dict[str, Any]]) -> dict[str, Any]:
    """Every episode the clock repairs changed, with its worst discrepancy, and those they refused."""
    resampled = {
        eid: r["repairs"]["resample"]["control"]
        for eid, r in sorted(repaired.items())
        if "control" in (r["repairs"].get("resample") or {})
    }
    retimed = {eid: r["repairs"]["retime"] for eid, r in sorted(repaired.items()) if "retime" in r["repairs"]}
    worst = max((a["worst_discrepancy_ms"] for a in resampled.values()), default=None)
    return {
        "resampled": {eid: a["worst_discrepancy_ms"] for eid, a in resampled.items()},
        "retimed": {eid: a["max_shift_s"] for eid, a in retimed.items()},
        "worst_discrepancy_ms": worst,
        "refused": [r["episode"] for r in removed if "may bridge" in r["message"]],
    }


def _write(
    inp: Input,
    out: Path,
    resolved: ResolvedContract,
    kept: list[EpisodeRef],
    repaired: dict[str, dict[str, Any]],
    scratch: Path | None,
    report: dict[str, Any],
    removed: list[dict[str, Any]],
    options: dict[str, Any],
    force: bool,
) -> list[Path]:
    entries = {e["id"]: e for e in inp.version["episodes"]}
    episodes, files = [], {}
    for ref in kept:
        entry = entries[ref.id]
        new = repaired.get(ref.id, {}).get("file")
        if new is not None:
            rel = f"episodes/{ref.id}.h5"
            files[rel] = scratch / new["name"]
            episodes.append(
                {
                    "id": ref.id,
                    "source": {"path": rel, "locator": None},
                    "hash": new["hash"],
                    "frames": new["frames"],
                    "bytes": new["bytes"],
                }
            )
        else:
            rel = entry["source"]["path"]
            files[rel] = inp.root / rel
            episodes.append(entry)
    sidecars: dict[str, Any] = dict(carried_sidecars(inp))
    sidecars["reports/clean.json"] = report
    sidecars["removed.json"] = removed_sidecar("clean", removed)
    plan = VersionPlan("clean", options, inp.version["name"], resolved, episodes, files, sidecars, parent_ref(inp, out))
    return write_version(out, plan, force)
