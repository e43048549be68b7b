"""clean: which episodes to drop (from validate's findings) and the opt-in safe repairs.

``drop_decision`` is pure over findings; ``repair_episode`` runs in a worker, applies the
requested repairs to one episode and, when something changed and a scratch folder is
given, writes the repaired episode there as a new canonical file. ``CleanStage`` is the stage.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from democli import __version__

from democli.checks import timing
from democli.checks.base import SEVERITY_ORDER
from democli.checks.values import QUATERNION_ERROR
from democli.checks.view import EpisodeView
from democli.contract import Contract
from democli.errors import UsageError
from democli.formats import READERS, Input
from democli.formats.episode import EpisodeRef
from democli.formats.writer import is_image
from democli.stages import repair
from democli.stages.base import Outcome, Removal, Setup, Stage, StageResult
from democli.version import read_sidecar, scratch_folder, sha256_file

REPAIRS = ("cast", "quaternions", "resample", "retime", "trim-idle")
CASTS = {("float64", "float32")}  # stored -> declared dtype pairs the cast repair may narrow

# What clean does about each dataset-level error (a finding with no episode; docs/clean.md).
DATASET_POLICY = {
    "F101": "not carried: the unreadable file belongs to no listed episode, so no episode is dropped for it",
    "F203": (
        "an episode whose declared video is missing has the camera key absent (S101) and is dropped for "
        "that; an episode whose data file is missing is not listed, so it is not in the version"
    ),
    "F204": (
        "a column stored unlike its declaration is absent to the contract (S101) or of another dtype "
        "(S103): dropped for that, or narrowed by --repair cast (float64 to a declared float32)"
    ),
}
# What a clock repair resolves (the policy is checks.timing.clock_verdict): a gap, dropped
# frames or jitter off the grid by resampling; a regular clock at another rate by retiming.
CLOCK_FINDINGS = {"T102": {"resample"}, "T103": {"resample", "retime"}, "T110": {"resample"}, "T109": {"retime"}}
DATASET_DEFAULT = "carried: democli writes its own manifest, and an export writes the target's metadata afresh"
MAX_MESSAGES = 5  # finding messages quoted per removed episode; the codes list them all


def resolved_by(repairs: tuple[str, ...], finding: dict, frames: int | None) -> bool:
    """Whether a requested repair removes the finding, so it does not count toward dropping.

    A denormalised quaternion (V104) is renormalised; an idle pause (T107) is cut when it
    touches the head or the tail of the episode.
    """
    if finding["code"] == "V104" and "quaternions" in repairs:
        return True
    if finding["code"] in CLOCK_FINDINGS and CLOCK_FINDINGS[finding["code"]] & set(repairs):
        return True  # the clock repair puts it on the grid, or drops the episode when it cannot
    if finding["code"] == "S103" and "cast" in repairs:
        return any(finding["message"].endswith(f"is {a}, the contract says {b}") for a, b in CASTS)
    if finding["code"] == "T107" and "trim-idle" in repairs and finding.get("frames") and frames:
        a, b = finding["frames"]
        return a == 0 or b >= frames - 1
    return False


def drop_decision(
    findings: list[dict], drop_on: str, repairs: tuple[str, ...], frames: int | None
) -> tuple[list[str], str] | None:
    """(codes, message) when the episode's findings reach ``drop_on``, else None."""
    bad = [
        f
        for f in findings
        if SEVERITY_ORDER[f["severity"]] >= SEVERITY_ORDER[drop_on] and not resolved_by(repairs, f, frames)
    ]
    if not bad:
        return None
    codes = sorted({f["code"] for f in bad})
    messages = [f"{f['code']}: {f['message']}" for f in bad[:MAX_MESSAGES]]
    if len(bad) > MAX_MESSAGES:
        messages.append(f"and {len(bad) - MAX_MESSAGES} more findings")
    return codes, "; ".join(messages)


@dataclass(frozen=True)
class RepairContext:
    root: str
    contract: Contract
    repairs: tuple[str, ...]
    scratch: str | None  # where repaired files go; None: work out the repairs, write nothing
    max_bridge_s: float | None = None  # the longest step the control resample bridges; None: 5 periods


def idle_mask(view: EpisodeView) -> np.ndarray | None:
    """Idle frames as rule T107 defines them; None when there is no position to judge motion by."""
    return timing.idle_mask(view) if view.positions() else None


def _read_all(view: EpisodeView) -> dict[str, Any]:
    """Every array of the episode by group; an image stack stored a frame a chunk stays in the
    file (``StoredFrames``): the repairs only keep, drop, repeat or reorder frames, and the
    rewrite copies their compressed chunks instead of decoding and compressing each again."""
    ep = view.episode
    stored = getattr(ep, "stored_frames", None)
    arrays: dict[str, Any] = {}
    for p in sorted(ep.arrays):
        frames = stored(p) if stored is not None and p not in view.read_errors else None
        arrays[p] = frames if frames is not None and is_image(frames) else view.read(p)
    out = {
        "timestamps": arrays.get("timestamps"),
        "observations": {},
        "observation_timestamps": {},
        "actions": {},
        "steps": {},
        "raw": {},
    }
    for path, value in arrays.items():
        parts = path.split("/")
        if len(parts) == 2 and parts[0] in ("observations", "observation_timestamps", "actions", "steps"):
            out[parts[0]][parts[1]] = value
        elif len(parts) == 3 and parts[0] == "raw" and parts[2] == "data":
            out["raw"][parts[1]] = (value, arrays.get(f"raw/{parts[1]}/timestamps"))
    if "actions" in arrays:  # the seeds' variant: /actions as one dataset
        out["actions"] = arrays["actions"]
    return out


def _trim(content: dict, head: int, tail: int) -> None:
    n = len(content["timestamps"])
    keep = slice(head, n - tail)
    content["timestamps"] = content["timestamps"][keep]
    for group in ("observations", "observation_timestamps", "steps"):
        content[group] = {k: v[keep] for k, v in content[group].items()}
    acts = content["actions"]
    content["actions"] = acts[keep] if isinstance(acts, np.ndarray) else {k: v[keep] for k, v in acts.items()}
    t0, t1 = content["timestamps"][0], content["timestamps"][-1]
    for name, (data, stamps) in list(content["raw"].items()):
        if stamps is None or data is None or len(stamps) != len(data):
            continue
        # One sample either side of the kept span, so resampling still has neighbours.
        lo = max(0, int(np.searchsorted(stamps, t0, side="right")) - 1)
        hi = min(len(stamps), int(np.searchsorted(stamps, t1, side="left")) + 1)
        content["raw"][name] = (data[lo:hi], stamps[lo:hi])


def _how(spec, arr: np.ndarray) -> str:
    """How a key of the control stream is resampled, as the contract says: images take the
    nearest frame, binary and discrete keys (and integers) hold, the rest is linear."""
    if (spec is not None and spec.is_image) or (arr.dtype.kind == "u" and arr.ndim >= 3):
        return "nearest"
    if (spec is not None and spec.kind in ("binary", "discrete")) or arr.dtype.kind in "biu":
        return "hold"
    return "linear"


def _clock_repair(ctx: RepairContext, content: dict, done: dict) -> str | None:
    """Retime or resample the control stream as the clock policy says; returns a drop message
    when the resample may not bridge a gap, else None. ``done`` gets the account."""
    ts = content["timestamps"]
    if ts is None or len(ts) < 2:
        return None
    c = ctx.contract
    verdict = timing.clock_verdict(ts, c.control_hz, c.max_gap_periods)
    if verdict is None or verdict["repair"] not in ctx.repairs:
        return None
    ts = np.asarray(ts, dtype=np.float64)
    if verdict["repair"] == "retime":
        new, account = repair.retime(ts, c.control_hz)
        for k, cap in list(content["observation_timestamps"].items()):
            if cap is not None and len(cap) == len(ts):
                content["observation_timestamps"][k] = cap + (new - ts)
        content["timestamps"] = new
        done["retime"] = {"finding": verdict["code"], **account}
        return None
    keys: dict[str, tuple] = {}
    for group in ("observations", "actions", "observation_timestamps", "steps"):
        arrays = content[group]
        if isinstance(arrays, np.ndarray):  # the seeds' variant: /actions as one dataset
            keys[group] = (arrays, "linear", None)
            continue
        for k, arr in arrays.items():
            if arr is None or len(arr) != len(ts):
                continue
            spec = c.keys.get(f"{'observations' if group == 'observation_timestamps' else group}/{k}")
            how = "nearest" if group == "steps" else _how(spec, arr)  # a reward or done is not interpolated
            q = (
                (spec.quaternion.start, spec.quaternion.stop)
                if (group != "observation_timestamps" and spec is not None and spec.quaternion is not None)
                else None
            )
            keys[f"{group}/{k}"] = (arr, how, q)
    bridge = ctx.max_bridge_s if ctx.max_bridge_s is not None else repair.MAX_BRIDGE_PERIODS / c.control_hz
    ticks, values, account = repair.resample_control(ts, c.control_hz, keys, bridge)
    if ticks is None:
        return f"{verdict['code']}: {account['refused']}; not resampled (--max-bridge raises the bound)"
    for path, value in values.items():
        if "/" not in path:
            content[path] = value
        else:
            group, k = path.split("/", 1)
            content[group][k] = value
    content["timestamps"] = ticks
    done.setdefault("resample", {})["control"] = {"finding": verdict["code"], **account}
    return None


def repair_episode(ctx: RepairContext, ref: EpisodeRef) -> dict[str, Any]:
    """Apply the requested repairs to one episode: {"id", "repairs", "drop", "file"}.

    ``drop`` is set when a repair finds what it must not fix (a quaternion beyond the
    tolerance); ``file`` names the repaired file in the scratch folder, or None when nothing
    changed (the parent's file is then linked as it is).
    """
    from democli.formats.writer import write_episode
    from democli.version import file_hash

    done: dict[str, Any] = {}
    with READERS[ref.format].open(Path(ctx.root), ref) as episode:
        view = EpisodeView(episode, ctx.contract)
        content = _read_all(view)
        changed = False
        if "trim-idle" in ctx.repairs:
            idle = idle_mask(view)
            if idle is not None:
                head, tail = repair.idle_ends(idle)
                if head or tail:
                    ts = content["timestamps"]
                    n = len(ts)
                    done["trim-idle"] = {
                        "head_frames": head,
                        "tail_frames": tail,
                        "head_s": round(float(ts[head] - ts[0]), 4),
                        "tail_s": round(float(ts[n - 1] - ts[n - 1 - tail]), 4),
                    }
                    _trim(content, head, tail)
                    changed = True
        if "resample" in ctx.repairs or "retime" in ctx.repairs:
            before = content["timestamps"]
            refused = _clock_repair(ctx, content, done)
            if refused is not None:
                return {
                    "id": ref.id,
                    "repairs": done,
                    "file": None,
                    "drop": {"codes": [refused.split(":", 1)[0]], "message": refused},
                }
            changed = changed or content["timestamps"] is not before
        if "cast" in ctx.repairs:
            for path, spec in sorted(ctx.contract.keys.items()):
                group, key = path.split("/", 1)
                arrays = content.get(group)
                value = arrays.get(key) if isinstance(arrays, dict) else None
                if value is None or (str(value.dtype), spec.dtype) not in CASTS:
                    continue
                narrowed, worst = repair.narrow(value, np.dtype(spec.dtype))
                if narrowed is None:
                    return {
                        "id": ref.id,
                        "repairs": done,
                        "file": None,
                        "drop": {
                            "codes": ["S103"],
                            "message": (
                                f"S103: {path} is {value.dtype} with values beyond {spec.dtype}'s range; not cast"
                            ),
                        },
                    }
                arrays[key] = narrowed
                done.setdefault("cast", {})[path] = {"from": str(value.dtype), "to": spec.dtype, "max_rounding": worst}
                changed = True
        if "quaternions" in ctx.repairs:
            for path, spec in sorted(ctx.contract.keys.items()):
                group, key = path.split("/", 1)
                arrays = content.get(group)
                if spec.quaternion is None or not isinstance(arrays, dict) or arrays.get(key) is None:
                    continue
                fixed, account = repair.renormalize_quaternions(
                    arrays[key], spec.quaternion.start, spec.quaternion.stop, QUATERNION_ERROR
                )
                if account["beyond_tolerance"]:
                    return {
                        "id": ref.id,
                        "repairs": done,
                        "file": None,
                        "drop": {
                            "codes": ["V105"],
                            "message": (
                                f"V105: quaternion norm of {path} is off 1 by more than {QUATERNION_ERROR:g} in "
                                f"{account['beyond_tolerance']} frames; not repaired"
                            ),
                        },
                    }
                if account["frames"]:
                    arrays[key] = fixed
                    done.setdefault("quaternions", {})[path] = {
                        "frames": account["frames"],
                        "max_deviation": round(account["max_deviation"], 6),
                    }
                    changed = True
        if "resample" in ctx.repairs and content["raw"] and content["timestamps"] is not None:
            ticks = np.asarray(content["timestamps"], dtype=np.float64)
            for name, (data, stamps) in sorted(content["raw"].items()):
                if data is None or stamps is None or len(stamps) != len(data) or len(stamps) == 0:
                    continue
                if name in content["observations"]:
                    done.setdefault("resample", {})[name] = {"skipped": f"observations/{name} exists"}
                    continue
                values, source, account = repair.resample_stream(stamps, data, ticks)
                content["observations"][name] = values
                if account["kind"] == "image":
                    content["observation_timestamps"][name] = source
                del content["raw"][name]
                done.setdefault("resample", {})[name] = account
                changed = True
        if not changed or ctx.scratch is None:
            return {"id": ref.id, "repairs": done, "drop": None, "file": None}
        target = Path(ctx.scratch) / f"{ref.id}.h5"
        write_episode(  # in the open file: the frames kept as they are stored are copied from it
            target,
            timestamps=content["timestamps"],
            observations=content["observations"],
            actions=content["actions"],
            metadata=episode.metadata_raw,
            observation_timestamps=content["observation_timestamps"] or None,
            raw=content["raw"] or None,
            steps=content["steps"] or None,
        )
    return {
        "id": ref.id,
        "repairs": done,
        "drop": None,
        "file": {
            "name": target.name,
            "hash": file_hash(target),
            "frames": int(len(content["timestamps"])),
            "bytes": target.stat().st_size,
        },
    }


# -- the stage ---------------------------------------------------------------------------------

DROP_ON = ("error", "warning")


def stored_report(inp: Input, contract_sha: str) -> dict[str, Any] | None:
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


@dataclass
class CleanResult(StageResult):
    report: dict[str, Any]
    removed: list[dict[str, Any]]
    out: Path | None
    checks: str  # "reused": IN's reports/validate.json; "rerun": checked again
    cleaned: list[Path] = field(default_factory=list)


class CleanStage(Stage[CleanResult]):
    """Drop the episodes whose findings reach ``drop_on`` and repair the rest as asked.

    The findings are IN's validate report when it still describes IN, else ``recheck()``'s
    (validate run again on IN)."""

    name = "clean"
    removes = True
    map = repair_episode

    def __init__(
        self,
        recheck: Callable[[], dict[str, Any]],
        drop_on: str = "error",
        repairs: tuple[str, ...] = (),
        max_bridge_s: float | None = None,
    ) -> None:
        if drop_on not in DROP_ON:
            raise UsageError(f"--drop-on must be one of {', '.join(DROP_ON)}; got {drop_on!r}")
        repairs = tuple(sorted(set(repairs)))
        if max_bridge_s is not None and not max_bridge_s > 0:
            raise UsageError(f"--max-bridge must be a positive number of seconds, got {max_bridge_s:g}")
        for r in repairs:
            if r not in REPAIRS:
                raise UsageError(f"--repair: unknown repair {r!r}; choose from {', '.join(REPAIRS)}")
        self.recheck, self.drop_on, self.repairs, self.max_bridge_s = recheck, drop_on, repairs, max_bridge_s
        self.scratch: Path | None = None

    def prepare(self, setup: Setup) -> None:
        inp = setup.inp
        report = stored_report(inp, setup.contract.sha256)
        self.checks = "reused"
        if report is None:
            self.checks = "rerun"
            report = self.recheck()
        frames = {e["id"]: e["frames"] for e in inp.version["episodes"]} if inp.manifest else {}
        by_episode: dict[str, list[dict[str, Any]]] = {}
        self.validated = {**report, "findings": setup.selection.keep(report["findings"])}
        for f in self.validated["findings"]:
            if f.get("episode") is not None:
                by_episode.setdefault(f["episode"], []).append(f)
        self.removed: list[Removal] = []
        self.keep: list[EpisodeRef] = []
        for ref in inp.refs:
            decision = drop_decision(by_episode.get(ref.id, []), self.drop_on, self.repairs, frames.get(ref.id))
            if decision is None:
                self.keep.append(ref)
            else:
                self.removed.append(Removal(ref.id, "finding", decision[1], tuple(decision[0])))
        if setup.out is not None and self.repairs:
            self.scratch = scratch_folder(setup.out, "clean")

    def items(self, setup: Setup) -> list[Any] | None:
        return self.keep if self.repairs and self.keep else None

    def context(self, setup: Setup) -> RepairContext:
        scratch = str(self.scratch) if self.scratch else None
        return RepairContext(str(setup.inp.root), setup.contract, self.repairs, scratch, self.max_bridge_s)

    def on_failure(self, item: Any, failure: Any) -> dict[str, Any]:
        return {
            "id": item.id,
            "repairs": {},
            "file": None,
            "drop": {
                "codes": ["F106"],
                "message": f"F106: repairing {item.path} failed: {failure.message} ({failure.kind})",
            },
        }

    def reduce(self, setup: Setup, results: Iterable[dict[str, Any]]) -> Outcome:
        inp, removed = setup.inp, self.removed
        repaired: dict[str, dict[str, Any]] = {}
        for res in sorted(results, key=lambda x: str(x["id"])):
            if res["drop"] is not None:
                removed.append(Removal(res["id"], "finding", res["drop"]["message"], tuple(res["drop"]["codes"])))
            elif res["repairs"] or res["file"]:
                repaired[res["id"]] = res
        removed.sort(key=lambda r: r.episode)
        gone = {r.episode for r in removed}
        report = self.validated
        sections = {
            "checks": self.checks,
            "drop_on": self.drop_on,
            "repair": list(self.repairs),
            "removed": [{"episode": r.episode, "codes": list(r.codes)} for r in removed],
            "dataset_errors": [
                {"code": f["code"], "key": f["key"], "action": DATASET_POLICY.get(f["code"], DATASET_DEFAULT)}
                for f in report["findings"]
                if f.get("episode") is None and f["severity"] == "error"
            ],
            "repaired": {eid: r["repairs"] for eid, r in sorted(repaired.items()) if r["repairs"]},
            "clock": _clock_summary(repaired, removed),
        }
        episodes, files = None, None
        if setup.out is not None:
            entries = {e["id"]: e for e in inp.version["episodes"]}
            episodes, files = [], {}
            for ref in self.keep:
                if ref.id in gone:
                    continue
                new = repaired.get(ref.id, {}).get("file")
                if new is not None:
                    assert self.scratch is not None  # a repaired file is written only with a scratch folder
                    rel = f"episodes/{ref.id}.h5"
                    files[rel] = self.scratch / new["name"]
                    source = {"path": rel, "locator": None}
                    episodes.append(
                        {
                            "id": ref.id,
                            "source": source,
                            "hash": new["hash"],
                            "frames": new["frames"],
                            "bytes": new["bytes"],
                        }
                    )
                else:
                    entry = entries[ref.id]
                    files[entry["source"]["path"]] = inp.root / entry["source"]["path"]
                    episodes.append(entry)
        return Outcome(
            report["episodes"]["checked"],
            report["findings"],
            sections=sections,
            removals=removed,
            options={"drop_on": self.drop_on, "repair": list(self.repairs), "max_bridge_s": self.max_bridge_s},
            episodes=episodes,
            files=files,
        )

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> CleanResult:
        return CleanResult(report, [r.to_dict() for r in outcome.removals], None, self.checks)

    def close(self) -> None:
        if self.scratch is not None:
            shutil.rmtree(self.scratch, ignore_errors=True)


def _clock_summary(repaired: dict[str, dict[str, Any]], removed: list[Removal]) -> dict[str, Any]:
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
        "refused": [r.episode for r in removed if "may bridge" in r.message],
    }
