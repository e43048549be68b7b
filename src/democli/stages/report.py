"""report: what a version holds, as numbers (JSON) and one HTML page (docs/report.md).

``ReportStage`` is the stage ``pipeline.run_stage`` runs. It streams: its map
(``episode_partial``) turns each episode into a small partial in a worker (dyadic histogram
counts per dimension, occupied workspace cells, its metrics and metadata), and its reduce
folds them in episode-id order into ``visual.document.ReportParts``, from which
``visual.document`` assembles the document. With -o its ``write`` draws the page
(``visual.html``) and writes that one file atomically. Nothing is written into the version;
an episode that could not be read is F106 (the stage's report) and is listed in the
document's ``summary.unreadable``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from democli.annotations.sidecar import read as read_annotation
from democli.checks.view import EpisodeView
from democli.contract import Contract
from democli.errors import OutputExistsError, UsageError
from democli.formats import open_episode
from democli.formats.episode import EpisodeRef
from democli.stages.base import Outcome, Setup, Stage
from democli.visual import accumulate as acc
from democli.visual.document import (
    ReportParts,
    build_document,
    findings_section,
    lineage_section,
    read_version_json,
)

TRACE_POINTS = 300  # samples per action dimension kept for a worst episode's plot


@dataclass(frozen=True)
class ReportContext:
    root: str
    contract: Contract
    traced: frozenset[str]  # episodes whose action traces the report draws
    # per traced episode, the raw-stream samples its findings name ({"raw/force": (17, 18)}):
    # a raw stream's finding (T106) counts that stream's own samples, so its times come from its clock
    raw_samples: dict[str, dict[str, tuple[int, ...]]] = field(default_factory=dict)


def _range_counts(arr: np.ndarray, lo: Any, hi: Any, continuous: bool, fraction: float) -> dict[str, list[int]]:
    tol = 1e-6 * (hi - lo)  # V103's notion of "at a bound"
    with np.errstate(invalid="ignore"):
        at = (np.abs(arr - lo) <= tol) | (np.abs(arr - hi) <= tol)
        clipped = (at.mean(axis=0) > fraction) if continuous and len(arr) else np.zeros(arr.shape[1], dtype=bool)
        return {
            "below": (arr < lo - tol).sum(axis=0).tolist(),
            "above": (arr > hi + tol).sum(axis=0).tolist(),
            "at_bound": at.sum(axis=0).tolist(),
            "saturated_episodes": clipped.astype(int).tolist(),
        }


def _trace(ts: np.ndarray | None, arrays: dict[str, np.ndarray], frames: int) -> dict[str, Any]:
    step = max(1, -(-frames // TRACE_POINTS))
    rows = np.arange(0, frames, step)
    t = ts[rows].tolist() if ts is not None and len(ts) == frames else (rows.astype(float)).tolist()
    return {"frames": rows.tolist(), "t": t, "keys": {p: a[rows].tolist() for p, a in sorted(arrays.items())}}


def _raw_times(view: EpisodeView, wanted: dict[str, tuple[int, ...]]) -> dict[str, dict[str, float]]:
    """The times, on the episode's clock, of the raw-stream samples its findings name:
    {"raw/force": {"17": 2.31, ...}} (a sample the stream does not have is left out)."""
    out: dict[str, dict[str, float]] = {}
    for key, samples in sorted(wanted.items()):
        path = f"{key}/timestamps"
        if path not in view.episode.arrays:
            continue
        rts = view.read(path)
        if rts is None or rts.ndim != 1:
            continue
        times = {str(i): float(rts[i]) for i in samples if 0 <= i < len(rts) and np.isfinite(rts[i])}
        if times:
            out[key] = times
    return out


def _raw_samples(worst: list[dict[str, Any]]) -> dict[str, dict[str, tuple[int, ...]]]:
    """Per worst episode, the samples of each raw stream its findings' frames name."""
    out: dict[str, dict[str, tuple[int, ...]]] = {}
    for w in worst:
        for f in w["findings"]:
            key = str(f.get("key") or "")
            if key.startswith("raw/") and f.get("frames"):
                have = out.setdefault(w["episode"], {}).get(key, ())
                out[w["episode"]][key] = tuple(sorted({*have, *(int(x) for x in f["frames"])}))
    return out


def episode_partial(ctx: ReportContext, ref: EpisodeRef) -> dict[str, Any]:
    """One episode's share of every figure (runs in a worker; images are read only for the few
    worst episodes' camera strips)."""
    from democli.stages.metrics import episode_metrics

    with open_episode(Path(ctx.root), ref, ctx.contract) as episode:
        view = EpisodeView(episode, ctx.contract)
        metadata, _ = view.metadata
        hist: dict[str, list[dict[str, Any]]] = {}
        ranges: dict[str, dict[str, list[int]]] = {}
        actions: dict[str, np.ndarray] = {}
        for path, spec in view.value_keys():
            if spec is None:
                continue
            arr = view.values(path)
            if arr is None:
                continue
            hist[path] = [acc.dyadic_partial(arr[:, d]) for d in range(arr.shape[1])]
            if spec.range is not None:
                ranges[path] = _range_counts(
                    arr, *spec.bounds(arr.shape[1]), spec.kind == "continuous", ctx.contract.saturation_fraction
                )
            if path.startswith("actions/"):
                actions[path] = arr
        occupancy: list[list[int]] = []
        for _key, pos in view.positions():
            if pos.shape[1] == 3:
                occupancy.extend(acc.occupancy_partial(pos))
        frames = int(view.frames or 0)
        out: dict[str, Any] = {
            "id": ref.id,
            "metadata": metadata,
            "frames": frames,
            "hist": hist,
            "ranges": ranges,
            "occupancy": occupancy,
            "metrics": episode_metrics(view),
        }
        if ref.id in ctx.traced and frames:
            from democli.visual.show import thumbnails

            out["trace"] = _trace(view.timestamps, actions, frames)
            if ctx.raw_samples.get(ref.id):
                out["trace"]["raw_t"] = _raw_times(view, ctx.raw_samples[ref.id])
            out["trace"]["cameras"] = thumbnails(view)  # a few frames a camera, for the worst episodes only
        return out


@dataclass
class ReportResult:
    document: dict[str, Any]
    out: Path | None = None
    # the unreadable episodes whose F106 the report keeps (the contract's rules:, --select/--ignore)
    failures: list[dict[str, Any]] = field(default_factory=list)
    report: dict[str, Any] = field(default_factory=dict)  # the stage's report: F106 / F108
    cleaned: list[Path] = field(default_factory=list)


class ReportStage(Stage[ReportResult]):
    """Every figure's numbers for a version; with -o, the self-contained HTML page too."""

    name = "report"
    version_needed = False  # prepare refuses a raw folder, with or without -o
    contract_optional = True  # ... so a raw folder without a contract hears that, not "no contract"
    unread = "left out of the report"
    map = episode_partial

    def prepare(self, setup: Setup) -> None:
        inp, version = setup.inp, setup.input_path
        if inp.manifest is None:
            raise UsageError(
                f"report needs a version folder; {version} has no dataset.json",
                hint=f"make one first: democli validate {version} -o VERSION",
            )
        if setup.out is not None and setup.out.exists() and not setup.run.force:
            raise OutputExistsError(f"{setup.out} already exists", hint="pass --force to replace it")
        manifest = inp.manifest
        present = {e["id"] for e in manifest["episodes"]}
        lineage_rows, reports, filter_removed = lineage_section(version)
        findings = findings_section(reports, present)

        def sidecar(name: str) -> Any:
            return read_version_json(inp.root / name) if name in manifest.get("sidecars", {}) else None

        self.parts = ReportParts(
            version,
            manifest,
            setup.contract,
            lineage_rows,
            reports,
            filter_removed,
            findings,
            present,
            splits_doc=sidecar("splits.json"),
            quality=sidecar("quality.json"),
            stats=sidecar("stats.json"),
        )

    def context(self, setup: Setup) -> ReportContext:
        worst = self.parts.findings["worst"]
        traced = frozenset(w["episode"] for w in worst)
        return ReportContext(str(setup.inp.root), setup.contract, traced, _raw_samples(worst))

    def reduce(self, setup: Setup, results: Iterable[dict[str, Any]]) -> Outcome:
        parts, root = self.parts, setup.inp.root
        assignment = (parts.splits_doc or {}).get("episodes", {})
        for p in results:
            if p.get("error"):  # F106, in setup.unread
                parts.failures.append({"episode": p["id"], "message": p["error"]})
                continue
            split = assignment.get(p["id"])
            for path, dims in p["hist"].items():
                targets = [parts.hists.setdefault(path, [acc.Histogram() for _ in dims])]
                if split in parts.per_split:
                    targets.append(parts.per_split[split].setdefault(path, [acc.Histogram() for _ in dims]))
                for target in targets:
                    for h, part in zip(target, dims):
                        h.add(part)
            for path, r in p["ranges"].items():
                into = parts.ranges.setdefault(path, {k: np.zeros(len(v), dtype=np.int64) for k, v in r.items()})
                for k, v in r.items():
                    into[k] += np.asarray(v, dtype=np.int64)
            parts.grid.add(p["occupancy"])
            if "trace" in p:
                parts.traces[p["id"]] = p["trace"]
            parts.records.append(
                {
                    "id": p["id"],
                    "metadata": p["metadata"],
                    "metrics": p["metrics"],
                    "frames": p["frames"],
                    "annotation": read_annotation(root, p["id"]),
                    "split": split,
                }
            )
        return Outcome(len(setup.inp.refs), list(setup.unread), extra={"document": build_document(parts)})

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> ReportResult:
        kept = {f["episode"] for f in report["findings"] if f["code"] == "F106"}
        failures = [f for f in self.parts.failures if f["episode"] in kept]
        return ReportResult(outcome.extra["document"], failures=failures, report=report)

    def write(self, setup: Setup, outcome: Outcome, report: dict[str, Any], result: ReportResult) -> list[Path]:
        """The page, one file replaced atomically: a reader never sees half a page."""
        from democli.version import write_file_atomically
        from democli.visual.html import render_html

        assert setup.out is not None
        write_file_atomically(setup.out, render_html(result.document, setup.run), force=setup.run.force)
        return []
