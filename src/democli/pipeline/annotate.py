"""annotate: machine proposals, Label Studio export and import, inter-annotator agreement.

Annotations live in ``annotations/<episode_id>.json`` sidecars (docs/annotations.md); the
episode files are never touched. ``auto`` and ``import`` write a new version (episodes
linked, every sidecar carried, the annotations rewritten); ``export`` writes a Label Studio
import folder; ``agreement`` only reads.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from democli import __version__
from democli.annotations import auto as auto_mod
from democli.annotations import labelstudio, sidecar
from democli.annotations.agreement import agreement as measure_agreement
from democli.checks.view import EpisodeView
from democli.contract import AnnotationSpec, Contract
from democli.errors import InputError, UsageError
from democli.formats import Input, open_episode
from democli.formats.episode import EpisodeRef
from democli.pipeline import (
    ResolvedContract,
    StageContext,
    episode_view,
    RunOptions,
    VersionPlan,
    carried_sidecars,
    check_output,
    failed,
    open_stage,
    parent_ref,
    read_failures,
    require_version,
    run_map,
    stage_report,
    write_version,
)
from democli.pipeline.split import same_episodes_plan
from democli.version import AtomicFolder, sha256_file

AUTO_BY = "democli annotate auto"


@dataclass
class AnnotateResult:
    report: dict[str, Any]
    annotations: dict[str, dict[str, Any]]
    out: Path | None = None
    cleaned: list[Path] = field(default_factory=list)


@dataclass
class AgreementResult:
    report: dict[str, Any]
    agreement: dict[str, Any]
    threshold: float
    passed: bool
    out: None = None


@dataclass(frozen=True)
class AutoContext:
    root: str
    contract: Contract
    spec: AnnotationSpec


def spec_of(contract: Contract) -> AnnotationSpec:
    return contract.annotation if contract.annotation is not None else AnnotationSpec()


def _gripper_key(contract: Contract, spec: AnnotationSpec) -> str | None:
    if spec.success.gripper is not None:
        return f"actions/{spec.success.gripper}"
    binary = [k for k, s in contract.actions.items() if s.kind == "binary"]
    return f"actions/{binary[0]}" if len(binary) == 1 else None


def propose(ctx: AutoContext, ref: EpisodeRef) -> dict[str, Any]:
    """One episode's machine proposal (runs in a worker)."""
    c, spec = ctx.contract, ctx.spec
    with open_episode(Path(ctx.root), ref, c) as episode:
        view = EpisodeView(episode, c)
        metadata, _ = view.metadata
        t = view.clean_timestamps
        positions = view.positions()
        gkey = _gripper_key(c, spec)
        gripper = view.values(gkey) if gkey else None
        out: dict[str, Any] = {
            "id": ref.id,
            "frames": view.frames,
            "task_variant": (metadata or {}).get("task_variant"),
        }
        if t is None:
            return {
                **out,
                "success": None,
                "segments": [],
                "evidence": {"reason": "timestamps are unusable"},
                "tests": {},
            }
        segments: list[dict[str, Any]] = []
        evidence: dict[str, Any] = {"reason": "no gripper key or no end-effector position"}
        if gripper is not None and positions:
            segments, evidence = auto_mod.segment(t, positions[0][1], gripper, spec.subtasks)
        region = None
        if spec.success.region is not None:
            r = spec.success.region[0]
            arr = view.values(f"observations/{r.key}")
            region = arr[:, r.start : r.stop] if arr is not None else None
        load = None
        if spec.success.load is not None:
            stream, axis, _ = spec.success.load
            data, stamps = f"raw/{stream}/data", f"raw/{stream}/timestamps"
            if data in episode.arrays and stamps in episode.arrays:
                values = np.asarray(episode.read(data), dtype=np.float64)
                values = values.reshape(len(values), -1)
                if axis < values.shape[1]:
                    load = (np.asarray(episode.read(stamps), dtype=np.float64), values[:, axis])
        verdict, tests = auto_mod.success(spec.success, t, gripper, region, load, segments)
        return {**out, "success": verdict, "segments": segments, "evidence": evidence, "tests": tests}


def _write(
    inp: Input,
    out: Path,
    resolved: ResolvedContract,
    command: str,
    options: dict[str, Any],
    docs: dict[str, dict[str, Any]],
    report: dict[str, Any],
    run: RunOptions,
) -> list[Path]:
    episodes_m, files = same_episodes_plan(inp)
    sidecars: dict[str, Any] = dict(carried_sidecars(inp))
    for eid, doc in docs.items():
        sidecars[sidecar.relpath(eid)] = doc
    sidecars[f"reports/{command.replace(' ', '-')}.json"] = report
    plan = VersionPlan(
        command, options, inp.version["name"], resolved, episodes_m, files, sidecars, parent_ref(inp, Path(out))
    )
    return write_version(Path(out), plan, run.force)


def _open(
    input_path: Path,
    out: Path | None,
    contract: Path | None,
    new_contract: bool,
    stage: str,
    needs_version: bool = False,
) -> tuple[Input, ResolvedContract]:
    inp, resolved = open_stage(stage, input_path, out, contract=contract, new_contract=new_contract, run=RunOptions())
    if needs_version:
        require_version(inp, stage)
    return inp, resolved


def auto(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    new_contract: bool = False,
    run: RunOptions | None = None,
) -> AnnotateResult:
    """Machine proposals for every episode of a version; with ``out``, a version carrying them."""
    run = run or RunOptions()
    inp, resolved = _open(input_path, out, contract, new_contract, "annotate auto")
    c = resolved.contract
    spec = spec_of(c)
    results = run_map(propose, AutoContext(str(inp.root), c, spec), list(inp.refs), run, failed)
    docs: dict[str, dict[str, Any]] = {}
    unsegmented: list[dict[str, Any]] = []
    counts = {"success": 0, "failure": 0, "unknown": 0, "segmented": 0}
    for r in sorted(results, key=lambda r: r["id"]):
        if r.get("error"):
            continue
        doc = sidecar.read(inp.root, r["id"]) or sidecar.empty(r["id"], r["task_variant"])
        if doc.get("task_variant") is None:
            doc["task_variant"] = r["task_variant"]
        doc["proposal"] = {
            "by": AUTO_BY,
            "success": r["success"],
            "tests": r["tests"],
            "segments": r["segments"],
            "evidence": r["evidence"],
        }
        docs[r["id"]] = sidecar.resolve(doc, spec.boundary_tolerance_frames)
        counts["success" if r["success"] is True else "failure" if r["success"] is False else "unknown"] += 1
        if r["segments"]:
            counts["segmented"] += 1
        else:
            unsegmented.append({"episode": r["id"], "reason": r["evidence"].get("reason")})
    report = stage_report(
        "annotate",
        c,
        len(results),
        read_failures(sorted(results, key=lambda r: r["id"]), "its annotation is unchanged"),
        run,
        annotate={"mode": "auto", "proposals": counts, "unsegmented": unsegmented, "subtasks": list(spec.subtasks)},
    )
    result = AnnotateResult(report, docs)
    if out is not None:
        result.out = Path(out)
        result.cleaned = _write(inp, Path(out), resolved, "annotate auto", {"mode": "auto"}, docs, report, run)
    return result


def import_label_studio(
    input_path: Path,
    export_file: Path,
    *,
    out: Path | None = None,
    adjudicator: str | None = None,
    contract: Path | None = None,
    new_contract: bool = False,
    run: RunOptions | None = None,
) -> AnnotateResult:
    """Merge a Label Studio JSON export into the version's sidecars, one entry per annotator."""
    run = run or RunOptions()
    inp, resolved = _open(input_path, out, contract, new_contract, "annotate import", True)
    spec = spec_of(resolved.contract)
    try:
        data = json.loads(Path(export_file).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UsageError(f"{export_file}: no such file") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(
            f"{export_file} is not valid JSON: {exc}", hint="export the Label Studio project as JSON"
        ) from None
    parsed = labelstudio.parse_export(data, str(export_file))
    known = {e["id"] for e in inp.version["episodes"]}
    unknown = sorted(set(parsed) - known)
    allowed = set(spec.subtasks)
    docs: dict[str, dict[str, Any]] = {}
    for eid in sorted(set(parsed) & known):
        doc = sidecar.read(inp.root, eid) or sidecar.empty(eid)
        annotators = dict(doc.get("annotators", {}))
        for name, entry in sorted(parsed[eid].items()):
            stray = sorted({s["label"] for s in entry["segments"]} - allowed)
            if stray:
                raise InputError(
                    f"{export_file}: {eid}, annotator {name}: sub-task labels {stray} are not in "
                    f"the contract's annotation.subtasks ({', '.join(spec.subtasks)})"
                )
            if name == adjudicator:
                entry = {**entry, "adjudicator": True}
            annotators[name] = entry
        doc["annotators"] = dict(sorted(annotators.items()))
        docs[eid] = sidecar.resolve(doc, spec.boundary_tolerance_frames, adjudicator)
    if adjudicator is not None and not any(adjudicator in parsed[e] for e in parsed):
        raise UsageError(
            f"--adjudicator {adjudicator}: no annotation in {export_file} is by them",
            hint="annotators are named by their email, or user_ID without one",
        )
    report = stage_report("annotate", resolved.contract, len(docs), [])
    set_by: dict[str, int] = {}
    for d in docs.values():
        key = (d.get("success") or {}).get("set_by") or "none"
        set_by[key] = set_by.get(key, 0) + 1
    report["annotate"] = {
        "mode": "import",
        "episodes": len(docs),
        "unknown_episodes": unknown,
        "annotators": sorted({n for e in parsed.values() for n in e}),
        "success_set_by": dict(sorted(set_by.items())),
        "adjudicator": adjudicator,
    }
    result = AnnotateResult(report, docs)
    if out is not None:
        result.out = Path(out)
        result.cleaned = _write(
            inp,
            Path(out),
            resolved,
            "annotate import",
            {"mode": "import", "adjudicator": adjudicator, "export_sha256": sha256_file(Path(export_file))},
            docs,
            report,
            run,
        )
    return result


def agreement(
    input_path: Path,
    *,
    contract: Path | None = None,
    new_contract: bool = False,
    tolerance: int | None = None,
    threshold: float | None = None,
) -> AgreementResult:
    inp, resolved = _open(input_path, None, contract, new_contract, "annotate agreement", True)
    spec = spec_of(resolved.contract)
    tol = spec.boundary_tolerance_frames if tolerance is None else tolerance
    if tol < 0:
        raise UsageError(f"--tolerance must be 0 or more, got {tol}")
    need = spec.min_agreement if threshold is None else threshold
    if not 0 <= need <= 1:
        raise UsageError(f"--min-agreement must be between 0 and 1, got {need:g}")
    docs = sidecar.read_all(inp.root, [e["id"] for e in inp.version["episodes"]])
    figures = measure_agreement(docs, tol)
    raw = figures["success"]["raw_agreement"]
    passed = raw is not None and raw >= need
    report = stage_report("annotate", resolved.contract, len(docs), [])
    report["agreement"] = {**figures, "min_agreement": need, "passed": passed}
    return AgreementResult(report, figures, need, passed)


# --------------------------------------------------------------------------- Label Studio export


@dataclass(frozen=True)
class VideoContext(StageContext):
    cameras: tuple[str, ...]
    fps: float
    video: bool


def render(ctx: VideoContext, ref: EpisodeRef) -> dict[str, Any]:
    """One episode's cameras side by side as an H.264 MP4 (runs in a worker; bytes go back)."""
    from democli.annotations.video import encode, side_by_side

    with episode_view(ctx, ref) as view:
        metadata, _ = view.metadata
        streams = [view.read(k) for k in ctx.cameras]
        streams = [s for s in streams if s is not None and s.ndim == 4 and s.dtype == np.uint8]
        frames = view.frames or 0
        data = None
        if ctx.video and streams:
            data = encode(side_by_side(streams), ctx.fps)
        return {"id": ref.id, "frames": frames, "video": data, "task_variant": (metadata or {}).get("task_variant")}


def export_label_studio(
    input_path: Path,
    *,
    out: Path,
    url_prefix: str = "/data/local-files/?d=",
    video: bool = True,
    contract: Path | None = None,
    new_contract: bool = False,
    run: RunOptions | None = None,
) -> AnnotateResult:
    """tasks.json, labeling_config.xml and videos/<id>.mp4 for a Label Studio project."""
    from democli.pipeline.export import EXPORT_MANIFEST, is_export

    run = run or RunOptions()
    check_output(input_path, out)
    inp, resolved = _open(input_path, None, contract, new_contract, "annotate export")
    c = resolved.contract
    spec = spec_of(c)
    cameras = tuple(
        spec_.path
        for spec_ in c.observations.values()
        if spec_.is_image and spec_.dtype == "uint8" and spec_.shape[-1] == 3
    )
    if video and not cameras:
        raise UsageError(
            f"the contract {c.name} declares no colour camera stream to render",
            hint="pass --no-video to export tasks without video",
        )
    if video:
        from democli.annotations.video import check_encoder

        check_encoder()
    results = run_map(render, VideoContext(str(inp.root), c, cameras, c.control_hz, video), list(inp.refs), run, failed)
    broken = [r for r in results if r.get("error")]
    if broken:
        raise InputError(
            f"episode {broken[0]['id']} cannot be read: {broken[0]['error']}",
            hint="validate and clean the version first",
        )
    tasks = []
    output = AtomicFolder(Path(out), force=run.force, replaceable=is_export, kind="export")
    with output:
        for r in sorted(results, key=lambda r: r["id"]):
            rel = f"videos/{r['id']}.mp4"
            if r["video"] is not None:
                output.write_bytes(rel, r["video"])
            doc = sidecar.read(inp.root, r["id"])
            tasks.append(
                labelstudio.task(
                    r["id"], url_prefix + rel, r["frames"], c.control_hz, r["task_variant"], (doc or {}).get("proposal")
                )
            )
        output.write_document("tasks.json", tasks)
        output.write_document("labeling_config.xml", labelstudio.labeling_config(spec.subtasks, c.control_hz))
        output.write_document(
            EXPORT_MANIFEST,
            {
                "democli": __version__,
                "format": "label-studio",
                "source": {
                    "name": inp.version["name"] if inp.manifest else Path(input_path).name,
                    "contract": c.info(),
                },
                "cameras": list(cameras),
                "fps": c.control_hz,
                "video": video,
                "url_prefix": url_prefix,
                "episodes": len(tasks),
            },
        )
        output.commit()
    report = stage_report("annotate", c, len(tasks), [])
    report["annotate"] = {
        "mode": "export",
        "format": "label-studio",
        "tasks": len(tasks),
        "videos": sum(1 for r in results if r.get("video") is not None),
    }
    result = AnnotateResult(report, {})
    result.out = Path(out)
    return result
