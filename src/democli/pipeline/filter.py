"""filter: quality metrics and composite scores; with -o, a version without the dropped episodes."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from democli import __version__
from democli.errors import UsageError
from democli.formats import Input
from democli.formats.episode import EpisodeRef
from democli.checks import emit
from democli.pipeline import (
    StageContext,
    episode_view,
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
from democli.pipeline.links import outside_link_findings
from democli.report import REPORT_SCHEMA
from democli.pipeline.split import same_episodes_plan
from democli.stages import filter as stage
from democli.stages.metrics import episode_metrics, parse_weights
from democli.annotations.sidecar import read as read_annotation


@dataclass
class FilterResult:
    report: dict[str, Any]
    quality: dict[str, Any]
    removed: list[dict[str, Any]]
    out: Path | None = None
    cleaned: list[Path] = field(default_factory=list)


def measure(ctx: StageContext, ref: EpisodeRef) -> dict[str, Any]:
    """Metadata and raw quality metrics of one episode (runs in a worker)."""
    with episode_view(ctx, ref) as view:
        metadata, _ = view.metadata
        return {"id": ref.id, "metadata": metadata, "metrics": episode_metrics(view)}


def filter_episodes(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    drop_bottom: float | None = None,
    weights: str | None = None,
    keep_failures: bool = False,
    keep_ids: Path | None = None,
    drop_ids: Path | None = None,
    new_contract: bool = False,
    input_format: str = "auto",
    run: RunOptions | None = None,
) -> FilterResult:
    """Score every episode, decide drops (DESIGN §6); with ``out``, write the filtered version.

    ``keep_ids`` / ``drop_ids``: a file of episode ids (``read_id_list``); the list alone then
    decides what is dropped (reason ``list``), every id checked against the input first."""
    if drop_bottom is not None and not 0 <= drop_bottom < 1:
        raise UsageError(f"--drop-bottom must be at least 0 and below 1, got {drop_bottom:g}")
    if keep_ids is not None and drop_ids is not None:
        raise UsageError("--keep-ids and --drop-ids cannot be given together", hint="give one list")
    listed = keep_ids if keep_ids is not None else drop_ids
    option = "--keep-ids" if keep_ids is not None else "--drop-ids"
    if listed is not None and (drop_bottom is not None or keep_failures):
        raise UsageError(
            f"{option} decides alone what is dropped; it cannot be combined with --drop-bottom or --keep-failures",
            hint="run filter twice: once by list, once by score",
        )
    ids = read_id_list(listed, option) if listed is not None else None
    w = parse_weights(weights)
    run = run or RunOptions()
    inp, resolved = open_stage(
        "filter", input_path, out, contract=contract, new_contract=new_contract, run=run, input_format=input_format
    )
    c = resolved.contract
    if ids is not None and listed is not None:  # before anything is read or written
        check_ids(
            ids, {r.id for r in inp.refs} | {e["id"] for e in (inp.manifest or {}).get("episodes", [])}, option, listed
        )
    raw = run_map(measure, StageContext(str(inp.root), c), list(inp.refs), run, failed)
    findings = read_failures(raw, "kept, unscored")
    links = outside_link_findings(inp, input_path)
    findings = sorted(findings + links, key=lambda f: f["episode"])
    records = stage.prepare(
        [{**r, "annotation": read_annotation(inp.root, r["id"])} for r in raw if not r.get("error")]
    )
    if ids is not None:  # the list decides alone: nothing dropped by score or as a failure
        drop_bottom, keep_failures = 0.0, True
    decisions = stage.decide(records, w, drop_bottom, keep_failures)
    listed_out = _listed_drops(inp, ids, keep_ids is not None) if ids is not None else set()
    for eid in listed_out & set(decisions):
        decisions[eid]["dropped"] = "list"
    basis = stage.score_basis(records, w, drop_bottom)
    operators = stage.operator_report(records, c.min_operator_success, c.max_duration_variance)
    kept_records = [r for r in records if decisions[r["id"]]["dropped"] is None]
    coverage = stage.coverage_report(kept_records, c.coverage_axes, c.metadata_allowed, c.min_per_cell)
    for op, row in operators.items():
        if row["flags"]:
            findings.append(
                emit(
                    "Q201",
                    key="metadata/operator_id",
                    message=f"operator {op}: {'; '.join(row['flags'])} ({row['episodes']} episodes)",
                )
            )
    for cell in coverage["under_filled"]:
        name = ",".join(f"{k}={v}" for k, v in cell["cell"].items())
        findings.append(
            emit(
                "Q202",
                key=f"coverage/{name}",
                message=f"{cell['episodes']} episodes in {name}; {cell['needed']} more needed "
                f"(min_per_cell {coverage['min_per_cell']})",
            )
        )
    episodes_q, removed = {}, []
    for r in records:
        d = decisions[r["id"]]
        entry = {
            "metrics": r["metrics"],
            "success": r["success"],
            "success_source": r["success_source"],
            "variant": r["variant"],
            "operator": r["operator"],
            "failure_mode": r["failure_mode"],
            **{k: v for k, v in d.items() if k != "dropped"},
        }
        if d["dropped"] is None:
            episodes_q[r["id"]] = entry
        else:
            message = (
                ""
                if d["dropped"] == "list"  # said below, for every list drop
                else "failed and not tagged as an intended failure (no failure_mode)"
                if d["dropped"] == "failure"
                else f"score {d['score']:.4f} in the bottom {basis[r['variant']]['drop_bottom']:g} of {r['variant']}"
            )
            removed.append(
                {
                    "episode": r["id"],
                    "reason": d["dropped"],
                    "codes": [],
                    "message": message,
                    "kept": None,
                    "distance": None,
                    "score": d.get("score"),
                    "metrics": {**r["metrics"], **{k: v for k, v in entry.items() if k != "metrics"}},
                }
            )
    unread = sorted(listed_out - {r["id"] for r in records})  # could not be read: dropped by the list all the same
    removed += [
        {
            "episode": eid,
            "reason": "list",
            "codes": [],
            "message": "",
            "kept": None,
            "distance": None,
            "score": None,
            "metrics": {},
        }
        for eid in unread
    ]
    listed_name = Path(listed).name if listed is not None else ""
    for x in removed:
        if x["reason"] == "list":
            x["message"] = (
                f"not in {option} {listed_name}" if keep_ids is not None else f"listed in {option} {listed_name}"
            )
    removed.sort(key=lambda x: x["episode"])
    quality = {
        "schema": REPORT_SCHEMA,
        "democli": __version__,
        "weights": w,
        "drop_bottom": drop_bottom,
        "keep_failures": keep_failures,
        "episodes": episodes_q,
        "operators": operators,
        "unknown_operators": stage.unknown_operators(records),
        "score_basis": basis,
        "coverage": coverage,
    }
    counts = {
        "failure": sum(1 for x in removed if x["reason"] == "failure"),
        "score": sum(1 for x in removed if x["reason"] == "score"),
    }
    if ids is not None:
        counts["list"] = len(removed)
    report = stage_report(
        "filter",
        c,
        len(raw) + len(inp.outside_links),
        findings,
        run,
        filter={
            "kept": len(episodes_q),
            "removed": counts,
            "operators": operators,
            "unknown_operators": quality["unknown_operators"],
            "score_basis": basis,
            "under_filled": coverage["under_filled"],
        },
    )
    result = FilterResult(report, quality, removed)
    if out is not None:
        result.out = Path(out)
        dropped = {x["episode"] for x in removed}
        episodes_m, files = same_episodes_plan(inp, {e["id"] for e in inp.version["episodes"]} - dropped)
        sidecars: dict[str, Any] = dict(carried_sidecars(inp))
        for rel in list(sidecars):  # a dropped episode's annotation leaves with it
            if rel.startswith("annotations/") and Path(rel).stem in dropped:
                del sidecars[rel]
        sidecars["quality.json"] = quality
        sidecars["removed.json"] = removed_sidecar("filter", removed)
        sidecars["reports/filter.json"] = report
        options: dict[str, Any] = {"drop_bottom": drop_bottom, "weights": w, "keep_failures": keep_failures}
        if ids is not None:
            options["keep_ids" if keep_ids is not None else "drop_ids"] = sorted(ids)
        plan = VersionPlan(
            "filter", options, inp.version["name"], resolved, episodes_m, files, sidecars, parent_ref(inp, Path(out))
        )
        result.cleaned = write_version(Path(out), plan, run.force)
    return result


def _listed_drops(inp: Input, ids: list[str], keep: bool) -> set[str]:
    """The input's episodes a --keep-ids (not listed) or --drop-ids (listed) list drops."""
    every = {r.id for r in inp.refs} | {e["id"] for e in (inp.manifest or {}).get("episodes", [])}
    chosen = set(ids)
    return {i for i in every if (i not in chosen) == keep}


ID_LIST_LIMIT = 64 << 20  # ~2.5 million ids of 25 characters


def read_id_list(path: Path, option: str) -> list[str]:
    """Episode ids from ``path``: one id a line (blank lines and ``#`` comments skipped), or JSON —
    a list of ids, or an object whose ``episode`` values at any depth are the ids (what ``report``
    and ``diff`` print: findings, worst-episodes tables) or whose ``episodes`` is a manifest's list."""
    import json

    from democli.safepath import read_named_text

    # a regular file of at most ID_LIST_LIMIT bytes: a FIFO or /dev/zero is refused, never read
    text = read_named_text(path, ID_LIST_LIMIT, option=option, hint="give a text file with one episode id a line")
    stripped = text.lstrip()
    if stripped[:1] in ("[", "{"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UsageError(
                f"{option} {path} is not valid JSON (line {exc.lineno}: {exc.msg})",
                hint="give one episode id a line, or the JSON that democli report prints",
            ) from None
        ids = _json_ids(data)
        if not ids:
            raise UsageError(
                f"{option} {path} holds no episode ids",
                hint="a JSON list of ids, or an object with 'episode' entries (democli report's JSON)",
            )
    else:
        ids = [line.split("#", 1)[0].strip() for line in text.splitlines()]
        ids = [i for i in ids if i]
    seen: dict[str, None] = {}
    for i in ids:
        seen.setdefault(i, None)
    return list(seen)


def _json_ids(data: Any) -> list[str]:
    if isinstance(data, list) and all(isinstance(x, str) for x in data):
        return list(data)
    out: list[str] = []
    if isinstance(data, dict) and isinstance(data.get("episodes"), list):
        out += [e["id"] for e in data["episodes"] if isinstance(e, dict) and isinstance(e.get("id"), str)]

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                if k == "episode" and isinstance(v, str):
                    out.append(v)
                else:
                    walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(data)
    return out


def check_ids(ids: list[str], known: set[str], option: str, path: Path) -> None:
    """Refuse ids the input does not hold, each with the nearest known ids."""
    import difflib

    unknown = [i for i in ids if i not in known]
    if not unknown:
        return
    shown = []
    for i in unknown[:5]:
        near = difflib.get_close_matches(i, sorted(known), n=3, cutoff=0.6)
        shown.append(f"{i} (nearest: {', '.join(near)})" if near else i)
    more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
    raise UsageError(
        f"{option} {path}: {len(unknown)} id(s) not in the input: {'; '.join(shown)}{more}; nothing was written",
        hint="democli info IN lists the episode ids; fix or remove these lines",
    )
