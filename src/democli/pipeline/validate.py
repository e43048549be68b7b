"""validate: check every episode of an input; with -o, write the first version folder."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from democli.checks import Finding
from democli.errors import UsageError
from democli.executors import Failure
from democli.formats import Input, open_input, units
from democli.formats.episode import EpisodeRef
from democli.pipeline import (
    ResolvedContract,
    RunOptions,
    VersionPlan,
    carried_sidecars,
    open_stage,
    parent_ref,
    require_version,
    run_map_ordered,
    selection,
    write_version,
)
from democli.pipeline.links import link_message
from democli.stages.validate import CheckContext, ReportBuilder, check_unit, failure_result
from democli.version import file_hash


@dataclass
class ValidateResult:
    report: dict[str, Any]
    out: Path | None
    input_format: str
    cached: int
    cleaned: list[Path] = field(default_factory=list)
    episode_facts: list[dict[str, Any]] = field(default_factory=list)  # id, hash (None unless hashed), frames, bytes

    @property
    def episodes(self) -> int:
        return int(self.report["episodes"]["checked"])


def _worker_failure(root: Path, hashes: bool) -> Callable[[tuple[EpisodeRef, ...], Failure], dict[str, Any]]:
    def convert(unit: tuple[EpisodeRef, ...], failure: Failure) -> dict[str, Any]:
        results = []
        for ref in unit:
            path = root / ref.path
            try:
                size, digest = path.stat().st_size, file_hash(path) if ref.locator is None and hashes else None
            except OSError:
                size, digest = 0, None
            results.append(
                failure_result(
                    ref,
                    "F106",
                    f"reading {ref.path}{' ' + ref.locator if ref.locator else ''}"
                    f" failed: {failure.message} ({failure.kind})",
                    digest=digest,
                    size=size,
                )
            )
        return {"id": unit[0].id, "results": results}

    return convert


def validate(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    input_format: str = "auto",
    select: tuple[str, ...] = (),
    ignore: tuple[str, ...] = (),
    deep: bool = False,
    follow_symlinks: bool = False,
    new_contract: bool = False,
    against: Path | None = None,
    hashes: bool | None = None,
    run: RunOptions | None = None,
) -> ValidateResult:
    """Check every episode of input_path; with ``out``, write the first version folder.

    ``against``: an existing version; its frozen contract is the default, and episodes of
    the input that duplicate one of its episodes are reported (Q304).
    ``hashes``: put each episode's content hash in ``episode_facts``. By default only when
    something keeps it: with ``out`` (the manifest) or a result cache (its key); a
    report-only run without a cache skips hashing (the report holds no hash). A caller that
    reads the hashes of a report-only run (append) passes True."""
    run = run or RunOptions()
    if hashes is None:
        hashes = out is not None or run.cache_dir is not None
    elif out is not None and not hashes:
        raise UsageError(
            "validate -o records every episode's hash in the manifest; hashes=False cannot be used with out"
        )
    run = replace(
        run,
        follow_symlinks=follow_symlinks or run.follow_symlinks,
        select=tuple(select) + run.select,
        ignore=tuple(ignore) + run.ignore,
    )
    if against is not None:
        require_version(open_input(Path(against)), "validate --against")
        if contract is None:
            contract = Path(against) / "contract.yaml"
    inp, resolved = open_stage(
        "validate",
        input_path,
        out,
        contract=contract,
        new_contract=new_contract,
        run=run,
        input_format=input_format,
        version_needed=False,
    )
    ctx = CheckContext(
        str(inp.root), resolved.contract, deep, str(run.cache_dir) if run.cache_dir is not None else None, hashes
    )
    # A unit is one episode, or every record of a TFRecord shard (it cannot seek to one).
    # Results are folded into the report as they arrive; only each episode's facts are kept.
    builder, facts = ReportBuilder(), []
    links = [
        failure_result(EpisodeRef(eid, rel), "F108", link_message(rel, input_path), digest=None, size=0)
        for eid, rel in inp.outside_links
    ]
    unit_results = run_map_ordered(check_unit, ctx, units(inp.refs), run, _worker_failure(inp.root, hashes))
    for r in itertools.chain((r for u in unit_results for r in u["results"]), links):
        builder.add(r)
        facts.append((r["id"], r["hash"], r["frames"], r["bytes"]))  # a tuple: a quarter of a dict's size
    facts.sort(key=lambda f: f[0])
    extra = _duplicates_of(Path(input_path), Path(against), resolved, input_format, run) if against else []
    report = builder.report(resolved.contract, selection(resolved.contract, run), inp.format, inp.facts, extra)
    cached = builder.cached
    result = ValidateResult(report, None, inp.format, cached)
    if out is not None:
        result.out = Path(out)
        result.cleaned = _write_validate_version(
            inp,
            Path(input_path),
            Path(out),
            resolved,
            facts,
            report,
            {"deep": deep, "select": list(run.select), "ignore": list(run.ignore), "input_format": inp.format},
            run.force,
        )
    result.episode_facts = [dict(zip(("id", "hash", "frames", "bytes"), f)) for f in facts]
    return result


def _duplicates_of(
    input_path: Path, against: Path, resolved: ResolvedContract, input_format: str, run: RunOptions
) -> list[Finding]:
    """Findings for input episodes that duplicate an episode of ``against`` (never within the input)."""
    from democli.pipeline.dedup import dedup

    report = dedup(
        input_path,
        against=against,
        contract=Path(resolved.source),
        input_format=input_format,
        new_contract=True,
        run=run,
    ).report
    return [Finding.from_dict(f) for f in report["findings"] if f["code"] == "Q304"]


def _write_validate_version(
    inp: Input,
    input_path: Path,
    out: Path,
    resolved: ResolvedContract,
    facts: list[tuple[Any, ...]],
    report: dict[str, Any],
    options: dict[str, Any],
    force: bool,
) -> list[Path]:
    by_id = {f[0]: f for f in facts}
    name = (
        inp.version["name"]
        if inp.manifest is not None
        else (input_path.resolve().name if input_path.is_dir() else input_path.stem)
    )
    episodes, files = [], {}
    for ref in inp.refs:
        if ref.locator is None:
            rel = f"episodes/{ref.id}.h5"
        elif inp.manifest is not None:
            rel = ref.path  # already placed by the version it comes from
        else:
            rel = f"sources/{ref.path}"  # a multi-episode source is linked once; episodes point into it
        files[rel] = inp.root / ref.path
        _, digest, frames, size = by_id[ref.id]
        episodes.append(
            {
                "id": ref.id,
                "source": {"path": rel, "locator": ref.locator},
                "hash": digest,
                "frames": frames,
                "bytes": size,
            }
        )
    if inp.manifest is None:
        for rel in inp.support:  # the metadata a foreign layout needs to be read again from sources/
            files[f"sources/{rel}"] = inp.root / rel
    elif (inp.root / "sources").is_dir():
        for p in sorted((inp.root / "sources").rglob("*")):
            if p.is_file():
                files[p.relative_to(inp.root).as_posix()] = p
    sidecars: dict[str, Any] = dict(carried_sidecars(inp))
    sidecars["reports/validate.json"] = report
    plan = VersionPlan("validate", options, name, resolved, episodes, files, sidecars, parent_ref(inp, out))
    return write_version(out, plan, force)
