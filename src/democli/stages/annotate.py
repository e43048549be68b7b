"""annotate on the runner: one stage per subcommand (docs/annotations.md).

``AutoStage`` maps ``propose`` (an episode's machine proposal) over a version and writes the
version carrying the proposals; ``ImportStage`` merges a Label Studio JSON export into the
sidecars, one entry per annotator; ``AgreementStage`` only reads them; ``LabelStudioStage``
maps ``render`` (an episode's cameras side by side as video) and writes a Label Studio import
folder, not a version, through the one atomic writer. Annotations live in
``annotations/<episode_id>.json`` sidecars; the episode files are never touched.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from democli import __version__
from democli.annotations import auto as auto_mod
from democli.annotations import labelstudio, sidecar
from democli.annotations.agreement import agreement as measure_agreement
from democli.checks.view import EpisodeView
from democli.contract import AnnotationSpec, Contract
from democli.errors import InputError, UsageError
from democli.formats import open_episode
from democli.formats.episode import EpisodeRef
from democli.stages.base import Outcome, Result, Setup, Stage, StageContext, StageResult, episode_view

AUTO_BY = "democli annotate auto"


@dataclass
class AnnotateResult(StageResult):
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


def spec_of(contract: Contract) -> AnnotationSpec:
    return contract.annotation if contract.annotation is not None else AnnotationSpec()


# --------------------------------------------------------------------------- auto


@dataclass(frozen=True)
class AutoContext:
    root: str
    contract: Contract
    spec: AnnotationSpec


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


class AutoStage(Stage[AnnotateResult]):
    """annotate auto: ``propose`` over every episode; ``reduce`` folds each proposal into the
    episode's sidecar; with -o, the version carrying every sidecar and the rewritten annotations."""

    name = "annotate"
    command = "annotate auto"
    unread = "its annotation is unchanged"
    map = propose

    def context(self, setup: Setup) -> AutoContext:
        return AutoContext(str(setup.inp.root), setup.contract, spec_of(setup.contract))

    def reduce(self, setup: Setup, results: Iterable[Result]) -> Outcome:
        inp, spec = setup.inp, spec_of(setup.contract)
        docs: dict[str, dict[str, Any]] = {}
        unsegmented: list[dict[str, Any]] = []
        counts = {"success": 0, "failure": 0, "unknown": 0, "segmented": 0}
        rows = list(results)
        for r in sorted(rows, key=lambda r: r["id"]):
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
        section = {"mode": "auto", "proposals": counts, "unsegmented": unsegmented, "subtasks": list(spec.subtasks)}
        return Outcome(
            len(rows),
            list(setup.unread),
            sections={"annotate": section},
            sidecars={sidecar.relpath(eid): doc for eid, doc in docs.items()},
            options={"mode": "auto"},
            extra={"docs": docs},
        )

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> AnnotateResult:
        return AnnotateResult(report, outcome.extra["docs"])


# --------------------------------------------------------------------------- import and agreement


class ImportStage(Stage[AnnotateResult]):
    """annotate import: no map; ``prepare`` reads the Label Studio export, ``reduce`` merges each
    annotator's entry into the episode's sidecar; with -o, the version carrying them."""

    name = "annotate"
    command = "annotate import"
    version_always = True

    def __init__(self, export_file: Path, adjudicator: str | None) -> None:
        self.export_file, self.adjudicator = Path(export_file), adjudicator
        self.parsed: dict[str, Any] = {}

    def items(self, setup: Setup) -> list[Any] | None:
        return None

    def prepare(self, setup: Setup) -> None:
        export_file = self.export_file
        try:
            data = json.loads(export_file.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise UsageError(f"{export_file}: no such file") from None
        except (ValueError, UnicodeDecodeError) as exc:
            raise InputError(
                f"{export_file} is not valid JSON: {exc}", hint="export the Label Studio project as JSON"
            ) from None
        self.parsed = labelstudio.parse_export(data, str(export_file))

    def reduce(self, setup: Setup, results: Iterable[Result]) -> Outcome:
        from democli.version import sha256_file

        inp, spec, parsed, adjudicator = setup.inp, spec_of(setup.contract), self.parsed, self.adjudicator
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
                        f"{self.export_file}: {eid}, annotator {name}: sub-task labels {stray} are not in "
                        f"the contract's annotation.subtasks ({', '.join(spec.subtasks)})"
                    )
                if name == adjudicator:
                    entry = {**entry, "adjudicator": True}
                annotators[name] = entry
            doc["annotators"] = dict(sorted(annotators.items()))
            docs[eid] = sidecar.resolve(doc, spec.boundary_tolerance_frames, adjudicator)
        if adjudicator is not None and not any(adjudicator in parsed[e] for e in parsed):
            raise UsageError(
                f"--adjudicator {adjudicator}: no annotation in {self.export_file} is by them",
                hint="annotators are named by their email, or user_ID without one",
            )
        set_by: dict[str, int] = {}
        for d in docs.values():
            key = (d.get("success") or {}).get("set_by") or "none"
            set_by[key] = set_by.get(key, 0) + 1
        section = {
            "mode": "import",
            "episodes": len(docs),
            "unknown_episodes": unknown,
            "annotators": sorted({n for e in parsed.values() for n in e}),
            "success_set_by": dict(sorted(set_by.items())),
            "adjudicator": adjudicator,
        }
        options = (
            {"mode": "import", "adjudicator": adjudicator, "export_sha256": sha256_file(self.export_file)}
            if setup.out is not None
            else {}
        )
        return Outcome(
            len(docs),
            [],
            sections={"annotate": section},
            sidecars={sidecar.relpath(eid): doc for eid, doc in docs.items()},
            options=options,
            extra={"docs": docs},
        )

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> AnnotateResult:
        return AnnotateResult(report, outcome.extra["docs"])


class AgreementStage(Stage[AgreementResult]):
    """annotate agreement: reads the sidecars only; Cohen's kappa and raw agreement against the threshold."""

    name = "annotate"
    command = "annotate agreement"
    version_always = True

    def __init__(self, tolerance: int | None, threshold: float | None) -> None:
        self.tolerance, self.threshold = tolerance, threshold
        self.tol, self.need = 0, 0.0

    def items(self, setup: Setup) -> list[Any] | None:
        return None

    def prepare(self, setup: Setup) -> None:
        spec = spec_of(setup.contract)
        self.tol = spec.boundary_tolerance_frames if self.tolerance is None else self.tolerance
        if self.tol < 0:
            raise UsageError(f"--tolerance must be 0 or more, got {self.tol}")
        self.need = spec.min_agreement if self.threshold is None else self.threshold
        if not 0 <= self.need <= 1:
            raise UsageError(f"--min-agreement must be between 0 and 1, got {self.need:g}")

    def reduce(self, setup: Setup, results: Iterable[Result]) -> Outcome:
        inp = setup.inp
        docs = sidecar.read_all(inp.root, [e["id"] for e in inp.version["episodes"]])
        figures = measure_agreement(docs, self.tol)
        raw = figures["success"]["raw_agreement"]
        passed = raw is not None and raw >= self.need
        section = {**figures, "min_agreement": self.need, "passed": passed}
        return Outcome(len(docs), [], sections={"agreement": section}, extra={"figures": figures, "passed": passed})

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> AgreementResult:
        return AgreementResult(report, outcome.extra["figures"], self.need, outcome.extra["passed"])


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


class LabelStudioStage(Stage[AnnotateResult]):
    """annotate export --label-studio: ``prepare`` picks the colour cameras and checks the encoder,
    the map renders each episode's video, ``reduce`` refuses an episode it could not read, and
    ``write`` writes tasks.json, labeling_config.xml and videos/<id>.mp4 into a Label Studio import
    folder (not a version) through the one atomic writer."""

    name = "annotate"
    command = "annotate export"
    version_needed = False  # OUT is a Label Studio folder, IN may be any folder with a contract
    map = render

    def __init__(self, url_prefix: str, video: bool) -> None:
        self.url_prefix, self.video = url_prefix, video
        self.cameras: tuple[str, ...] = ()

    def prepare(self, setup: Setup) -> None:
        c = setup.contract
        self.cameras = tuple(
            spec_.path
            for spec_ in c.observations.values()
            if spec_.is_image and spec_.dtype == "uint8" and spec_.shape[-1] == 3
        )
        if self.video and not self.cameras:
            raise UsageError(
                f"the contract {c.name} declares no colour camera stream to render",
                hint="pass --no-video to export tasks without video",
            )
        if self.video:
            from democli.annotations.video import check_encoder

            check_encoder()

    def context(self, setup: Setup) -> VideoContext:
        c = setup.contract
        return VideoContext(str(setup.inp.root), c, self.cameras, c.control_hz, self.video)

    def reduce(self, setup: Setup, results: Iterable[Result]) -> Outcome:
        rows = sorted(results, key=lambda r: r["id"])
        broken = [r for r in rows if r.get("error")]
        if broken:
            raise InputError(
                f"episode {broken[0]['id']} cannot be read: {broken[0]['error']}",
                hint="validate and clean the version first",
            )
        section = {
            "mode": "export",
            "format": "label-studio",
            "tasks": len(rows),
            "videos": sum(1 for r in rows if r.get("video") is not None),
        }
        return Outcome(len(rows), list(setup.unread), sections={"annotate": section}, extra={"rows": rows})

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> AnnotateResult:
        return AnnotateResult(report, {})

    def write(self, setup: Setup, outcome: Outcome, report: dict[str, Any], result: AnnotateResult) -> list[Path]:
        from democli.stages.export import EXPORT_MANIFEST, is_export
        from democli.version import AtomicFolder

        inp, c, out = setup.inp, setup.contract, setup.out
        assert out is not None
        tasks = []
        output = AtomicFolder(out, force=setup.run.force, replaceable=is_export, kind="export")
        with output:
            for r in outcome.extra["rows"]:
                rel = f"videos/{r['id']}.mp4"
                if r["video"] is not None:
                    output.write_bytes(rel, r["video"])
                doc = sidecar.read(inp.root, r["id"])
                tasks.append(
                    labelstudio.task(
                        r["id"],
                        self.url_prefix + rel,
                        r["frames"],
                        c.control_hz,
                        r["task_variant"],
                        (doc or {}).get("proposal"),
                    )
                )
            output.write_document("tasks.json", tasks)
            output.write_document("labeling_config.xml", labelstudio.labeling_config(spec_of(c).subtasks, c.control_hz))
            output.write_document(
                EXPORT_MANIFEST,
                {
                    "democli": __version__,
                    "format": "label-studio",
                    "source": {
                        "name": inp.version["name"] if inp.manifest else setup.input_path.name,
                        "contract": c.info(),
                    },
                    "cameras": list(self.cameras),
                    "fps": c.control_hz,
                    "video": self.video,
                    "url_prefix": self.url_prefix,
                    "episodes": len(tasks),
                },
            )
            output.commit()
        return list(output.cleaned)
