"""Run a stage: open the input, resolve the contract, map over episodes on an executor,
reduce in episode-id order, and write the output version atomically.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from democli import __version__
from democli.cache import default_cache_dir
from democli.checks import Selection
from democli.contract import Contract, load_contract
from democli.errors import UsageError
from democli.executors import Failure, Limits, get_executor
from democli.formats import Input, open_input
from democli.formats.episode import EpisodeRef
from democli.stages.validate import CheckContext, build_report, check_episode, failure_result
from democli.version import MANIFEST, VersionWriter, build_manifest, file_hash, sha256_file

Progress = Callable[[int, int], None]  # (done, total)


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class RunOptions:
    """Options every stage shares; none of them changes what a stage writes."""

    workers: int = field(default_factory=default_workers)
    executor: str = "local"
    max_memory_mb: int | None = 4096
    timeout_s: float | None = 600.0
    cache_dir: Path | None = field(default_factory=default_cache_dir)  # None: no cache
    force: bool = False
    progress: Progress | None = None


@dataclass(frozen=True)
class ResolvedContract:
    contract: Contract
    text: str
    source: str  # where it came from, for messages


def resolve_contract(inp: Input, given: Path | None, new_contract: bool) -> ResolvedContract:
    """--contract PATH, else the input version's frozen contract, else IN/contract.yaml (DESIGN §1)."""
    recorded = inp.root / "contract.yaml" if inp.manifest is not None else None
    if given is not None:
        contract = load_contract(given)
        if recorded is not None and recorded.is_file() and not new_contract:
            frozen = load_contract(recorded)
            if frozen.sha256 != contract.sha256:
                raise UsageError(
                    f"{given} differs from the contract recorded in {inp.root} "
                    f"({frozen.name} {frozen.version})",
                    hint="pass --new-contract to check this version against the new contract")
        return ResolvedContract(contract, Path(given).read_text(encoding="utf-8"), str(given))
    candidate = recorded if recorded is not None else inp.root / "contract.yaml"
    if candidate.is_file():
        return ResolvedContract(load_contract(candidate), candidate.read_text(encoding="utf-8"), str(candidate))
    raise UsageError(f"no contract for {inp.root}: pass --contract PATH or put a contract.yaml in the folder",
                     hint="democli contract check FILE checks one; contracts/ has a reference")


def run_map(fn, context: Any, refs: list[EpisodeRef], run: RunOptions,
            on_failure: Callable[[EpisodeRef, Failure], dict]) -> list[dict]:
    """Map fn over refs on the chosen executor; worker failures become results via on_failure."""
    limits = Limits(memory_mb=run.max_memory_mb, timeout_s=run.timeout_s)
    results: list[dict | None] = [None] * len(refs)
    done = 0
    if run.progress:
        run.progress(0, len(refs))
    workers = min(run.workers, len(refs)) if run.workers > 0 else 0
    with get_executor(run.executor, workers, limits) as executor:
        for index, result in executor.map(fn, refs, context):
            results[index] = on_failure(refs[index], result) if isinstance(result, Failure) else result
            done += 1
            if run.progress:
                run.progress(done, len(refs))
    return [r for r in results if r is not None]


@dataclass
class ValidateResult:
    report: dict[str, Any]
    out: Path | None
    input_format: str
    cached: int
    cleaned: list[Path] = field(default_factory=list)

    @property
    def episodes(self) -> int:
        return self.report["episodes"]["checked"]


def _worker_failure(root: Path):
    def convert(ref: EpisodeRef, failure: Failure) -> dict:
        path = root / ref.path
        try:
            size, digest = path.stat().st_size, file_hash(path)
        except OSError:
            size, digest = 0, None
        return failure_result(ref, "F106", f"reading {ref.path} failed: {failure.message} ({failure.kind})",
                              digest=digest, size=size)
    return convert


def validate(input_path: Path, *, out: Path | None = None, contract: Path | None = None,
             input_format: str = "auto", select: tuple[str, ...] = (), ignore: tuple[str, ...] = (),
             deep: bool = False, follow_symlinks: bool = False, new_contract: bool = False,
             run: RunOptions | None = None) -> ValidateResult:
    """Check every episode of input_path; with ``out``, write the first version folder."""
    run = run or RunOptions()
    inp = open_input(Path(input_path), input_format, follow_symlinks=follow_symlinks)
    resolved = resolve_contract(inp, contract, new_contract)
    selection = Selection(select, ignore, dict(resolved.contract.rules))
    _check_rule_overrides(resolved)
    if out is not None:
        _refuse_inside(Path(input_path), Path(out))
    ctx = CheckContext(str(inp.root), resolved.contract, deep,
                       str(run.cache_dir) if run.cache_dir is not None else None)
    results = run_map(check_episode, ctx, list(inp.refs), run, _worker_failure(inp.root))
    results += [failure_result(EpisodeRef(_id_of(rel), rel), "F108",
                               f"{rel} is a symbolic link to a file outside {input_path}; not followed "
                               "(pass --follow-symlinks to follow it)", digest=None, size=0)
                for rel in inp.outside_links]
    report = build_report(results, resolved.contract, selection, inp.format)
    cached = sum(1 for r in results if r.get("cached"))
    result = ValidateResult(report, None, inp.format, cached)
    if out is not None:
        result.out = Path(out)
        result.cleaned = _write_validate_version(inp, Path(input_path), Path(out), resolved, results, report,
                                                 {"deep": deep, "select": list(select), "ignore": list(ignore),
                                                  "input_format": inp.format}, run.force)
    return result


def _id_of(rel: str) -> str:
    from democli.formats import episode_id
    return episode_id(rel)


def _check_rule_overrides(resolved: ResolvedContract) -> None:
    from democli.checks import REGISTRY
    from democli.errors import ContractError

    c = resolved.contract
    for code in c.rules:
        if code not in REGISTRY:
            raise ContractError(f"no rule {code}", path=resolved.source, line=c.line_of(f"rules.{code}"),
                                field=f"rules.{code}", hint="democli rules lists the codes")


def _refuse_inside(input_path: Path, out: Path) -> None:
    src, dst = input_path.resolve(), out.resolve()
    if dst == src or src in dst.parents:
        raise UsageError(f"-o {out} is inside the input {input_path}; write the version beside it",
                         hint="e.g. -o build/01-validate")


def _write_validate_version(inp: Input, input_path: Path, out: Path, resolved: ResolvedContract,
                            results: list[dict], report: dict, options: dict, force: bool) -> list[Path]:
    by_id = {r["id"]: r for r in results}
    parent = None
    name = input_path.resolve().name if input_path.is_dir() else input_path.stem
    if inp.manifest is not None:
        name = inp.manifest["name"]
        parent = {"path": os.path.relpath(inp.root.resolve(), out.resolve().parent / out.name),
                  "sha256": sha256_file(inp.root / MANIFEST)}
    with VersionWriter(out, force=force) as writer:
        episodes = []
        for ref in inp.refs:
            r = by_id[ref.id]
            rel = f"episodes/{ref.id}.h5"
            writer.add_episode_file(inp.root / ref.path, rel)
            episodes.append({"id": ref.id, "source": {"path": rel, "locator": ref.locator},
                             "hash": r["hash"], "frames": r["frames"], "bytes": r["bytes"]})
        writer.write_text("contract.yaml", resolved.text)
        writer.write_json("reports/validate.json", report)
        writer.commit(build_manifest(
            name=name, contract=resolved.contract.info(), parent=parent,
            stage={"command": "validate", "options": options, "democli": __version__},
            sidecars={}, episodes=episodes))
        return list(writer.cleaned)
