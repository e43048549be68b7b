"""validate: every rule on every episode (the map), dataset-level rules (the reduce), a report.

``check_episode`` runs in a worker process; it gets only picklable arguments and returns a
small plain dict, so any executor can run it. Results are cached by content hash.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from democli import __version__
from democli.cache import ResultCache
from democli.checks import REGISTRY, EpisodeView, Finding, Selection, finish_dataset, run_rules
from democli.checks.base import SEVERITY_ORDER
from democli.contract import Contract
from democli.formats import READERS
from democli.formats.episode import EpisodeRef
from democli.version import file_hash


@dataclass(frozen=True)
class CheckContext:
    root: str
    contract: Contract
    deep: bool
    cache_dir: str | None


def check_episode(ctx: CheckContext, ref: EpisodeRef) -> dict[str, Any]:
    """Findings (default severities), dataset-rule partials, hash, frames and bytes of one episode."""
    path = Path(ctx.root) / ref.path
    cache = ResultCache(Path(ctx.cache_dir) if ctx.cache_dir else None)
    size = path.stat().st_size
    digest = cache.file_hash(path, file_hash)
    key = cache.result_key("validate", digest, ref.locator, ctx.contract.sha256, __version__, ctx.deep)
    hit = cache.get_result(key)
    if hit is not None:
        return {**hit, "id": ref.id, "findings": [{**f, "episode": ref.id} for f in hit["findings"]],
                "cached": True}
    try:
        episode = READERS[ref.format].open(Path(ctx.root), ref)
    except MemoryError:
        raise
    except Exception as exc:
        findings = [Finding("F101", REGISTRY["F101"].severity, ref.id, None, None,
                            f"cannot open {ref.path}: {_reason(exc)}")]
        result = {"hash": digest, "frames": 0, "bytes": size, "findings": [f.to_dict() for f in findings],
                  "partials": {}}
    else:
        with episode:
            view = EpisodeView(episode, ctx.contract, ctx.deep)
            findings, partials = run_rules(view)
            result = {"hash": digest, "frames": int(view.frames or 0), "bytes": size,
                      "findings": [f.to_dict() for f in findings], "partials": partials}
    cache.put_result(key, {**result, "findings": [{**f, "episode": None} for f in result["findings"]]})
    return {**result, "id": ref.id, "cached": False}


def _reason(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def failure_result(ref: EpisodeRef, code: str, message: str, *, digest: str | None, size: int) -> dict[str, Any]:
    f = Finding(code, REGISTRY[code].severity, ref.id, None, None, message)
    return {"id": ref.id, "hash": digest, "frames": 0, "bytes": size, "findings": [f.to_dict()],
            "partials": {}, "cached": False}


def build_report(results: Iterable[dict[str, Any]], contract: Contract, selection: Selection,
                 input_format: str) -> dict[str, Any]:
    """Merge per-episode results in episode-id order into the JSON report of DESIGN §5."""
    ordered = sorted(results, key=lambda r: r["id"])
    findings: list[Finding] = []
    partials: dict[str, list] = {}
    for r in ordered:
        findings.extend(Finding.from_dict(f) for f in r["findings"])
        for code, partial in r.get("partials", {}).items():
            partials.setdefault(code, []).append(partial)
    findings.extend(finish_dataset(partials, contract))
    findings = selection.apply(findings)
    with_errors = {f.episode for f in findings if f.episode is not None and f.severity == "error"}
    with_warnings = {f.episode for f in findings if f.episode is not None and f.severity == "warning"}
    counts: dict[str, int] = {}
    for f in findings:
        counts[f.code] = counts.get(f.code, 0) + 1
    return {
        "democli": __version__,
        "stage": "validate",
        "contract": contract.info(),
        "input_format": input_format,
        "episodes": {"checked": len(ordered), "with_errors": len(with_errors),
                     "with_warnings": len(with_warnings)},
        "counts": dict(sorted(counts.items())),
        "findings": [f.to_dict() for f in findings],
    }


def worst_severity(report: dict[str, Any]) -> str | None:
    worst = None
    for f in report["findings"]:
        if worst is None or SEVERITY_ORDER[f["severity"]] > SEVERITY_ORDER[worst]:
            worst = f["severity"]
    return worst
