"""Run a stage: open the input, resolve the contract, map over episodes on an executor,
reduce in episode-id order, and write the output version atomically.

``run_stage(stage, IN, OUT, ...)`` is the one runner; a stage is a ``democli.stages.base.Stage``
subclass in ``stages/<stage>.py`` and ``pipeline/<stage>.py`` is its public function (option
checks, then ``run_stage``). In this order, for every stage:

1. ``open_stage``: refuse an ``-o`` that is the input, inside it or a version of its lineage
   (``check_output``), open the input, require a version when writing one, resolve the contract;
   the same for each of ``more_inputs`` (merge's other versions), into ``setup.inputs``;
   then the stage's ``prepare`` checks its options against the input;
2. ``run_map_ordered`` of the stage's ``map`` over its ``items``: the executor, its limits,
   refused links, progress; a worker's failure becomes ``stage.on_failure(item, failure)``
   (by default ``{id, error, kind}``, which becomes an F106 finding; F108 for each link IN left out),
   into ``setup.unread``; a stage with ``keep_executor`` has one executor for the whole run
   (``KeptExecutor``), its map and its ``setup.map`` calls, closed when the run ends;
3. the stage's ``reduce``: its findings made by ``checks.emit(code, ...)``, its removals as
   ``Removal``, its sidecars and report sections;
4. ``stage_report``: DESIGN §5's report with the contract's ``rules:`` and --select/--ignore,
   its ``episodes`` block counting the episodes kept and removed by reason (``episode_flow``);
5. ``write_version`` of a ``VersionPlan`` (episodes, linked files, carried sidecars less a
   removed episode's annotation and those the stage sets to None, the stage's own, its report
   and removed.json) through the one atomic writer (``version.AtomicFolder``); a stage that
   writes something else (export's folder, report's page) does so in its ``write``, through
   the same writer family (``AtomicFolder``, ``write_file_atomically`` for one file).
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Literal, Sequence, overload

from democli import __version__
from democli.cache import default_cache_dir
from democli.contract import Contract, load_contract
from democli.errors import DemocliError, InputError, UsageError
from democli.executors import Failure, Limits, get_executor
from democli.formats import Input
from democli.formats.episode import EpisodeRef
from democli.stages.base import R
from democli.stages.base import Opened as Opened
from democli.stages.base import Outcome as Outcome
from democli.stages.base import Removal as Removal
from democli.stages.base import Setup as Setup
from democli.stages.base import Stage as Stage
from democli.stages.base import StageContext as StageContext
from democli.stages.base import episode_view as episode_view
from democli.version import (
    MANIFEST,
    VersionWriter,
    build_manifest,
    crash_point,
    read_manifest,
    read_sidecar,
    sha256_file,
)

if TYPE_CHECKING:
    from democli.checks import Selection

Progress = Callable[[int, int], None]  # (done, total)
Result = dict[str, Any]  # what a stage's per-episode function returns for one episode
EpisodeFn = Callable[[Any, Any], Result]  # (context, item) -> result, run in a worker
OnFailure = Callable[[Any, Failure], Result]  # a worker's failure on an item, as its result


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
    ray_address: str | None = None
    max_memory_mb: int | None = 4096
    timeout_s: float | None = 600.0
    cache_dir: Path | None = field(default_factory=default_cache_dir)  # None: no cache
    force: bool = False
    progress: Progress | None = None
    # Read episode files that are symbolic links to outside the input (DVC, git-annex, NAS).
    follow_symlinks: bool = False
    # --select / --ignore: which rules the report keeps (with the contract's rules:), every stage.
    select: tuple[str, ...] = ()
    ignore: tuple[str, ...] = ()

    @property
    def limits(self) -> Limits:
        """Each worker's limits (--max-memory-mb, --timeout), for every executor the run starts."""
        return Limits(memory_mb=self.max_memory_mb, timeout_s=self.timeout_s)


def removed_sidecar(stage: str, removed: Iterable[Removal | dict[str, Any]]) -> dict[str, Any]:
    """removed.json of a stage: its Removals in episode order."""
    from democli.report import REPORT_SCHEMA

    rows = [r.to_dict() if isinstance(r, Removal) else r for r in removed]
    return {"schema": REPORT_SCHEMA, "stage": stage, "removed": rows}


def selection(contract: Contract | None, run: RunOptions) -> Selection:
    """The contract's rules: and the run's --select/--ignore, applied once to every stage's report."""
    from democli.checks import Selection

    return Selection(run.select, run.ignore, dict(contract.rules) if contract is not None else {})


def stage_report(
    stage: str,
    contract: Contract | dict[str, Any] | None,
    checked: int,
    findings: Iterable[Any],
    run: RunOptions | None = None,
    **sections: Any,
) -> dict[str, Any]:
    """DESIGN §5's report of a stage: its findings after the selection, counted; ``sections``
    are the stage's own keys (``filter``, ``split``, ...)."""
    info = (
        contract.info()
        if isinstance(contract, Contract)
        else contract or {"name": "(none)", "version": "-", "sha256": None}
    )
    kept = selection(contract if isinstance(contract, Contract) else None, run or RunOptions()).keep(
        f.to_dict() if hasattr(f, "to_dict") else f for f in findings
    )
    from democli.report import REPORT_SCHEMA, episode_counts

    counts: dict[str, int] = {}
    for f in kept:
        counts[f["code"]] = counts.get(f["code"], 0) + 1
    return {
        "schema": REPORT_SCHEMA,
        "democli": __version__,
        "stage": stage,
        "contract": info,
        "episodes": {**episode_counts(kept, checked), **episode_flow(checked, ())},
        "counts": dict(sorted(counts.items())),
        "findings": kept,
        **sections,
    }


def episode_flow(checked: int, removals: Iterable[Removal]) -> dict[str, Any]:
    """The ``episodes`` block's flow, the same in every stage's report: how many of the episodes
    in are kept, and how many each reason removed (docs/reports.md)."""
    removed: dict[str, int] = {}
    for r in removals:
        removed[r.reason] = removed.get(r.reason, 0) + 1
    return {"kept": checked - sum(removed.values()), "removed": dict(sorted(removed.items()))}


def check_output(input_path: Path | None, out: Path | None, option: str = "-o") -> None:
    """Refuse an output that is the input, inside it, or a version the input descends from
    (symbolic links resolved first): writing there would modify what the user gave, or loop the
    lineage. Every writer calls this before it writes anything."""
    if out is None or input_path is None:
        return
    src, dst = Path(input_path).resolve(), Path(out).resolve()
    if dst == src or src in dst.parents:
        raise UsageError(
            f"{option} {out} is inside the input {input_path}; nothing is written into the input",
            hint="write it beside the input, e.g. -o build/01-validate",
        )
    for ancestor in _lineage(src):
        if dst == ancestor or ancestor in dst.parents:
            raise UsageError(
                f"{option} {out} is {ancestor.name}, a version {input_path} was made from; "
                "replacing it would break the lineage",
                hint="write the new version beside it, e.g. under another name",
            )


def _lineage(root: Path) -> list[Path]:
    """The resolved folders of root's parent versions, nearest first (a loop or a damaged manifest ends it)."""
    seen: list[Path] = []
    current = root
    while current.is_dir() and (current / MANIFEST).is_file() and len(seen) < 1000:
        try:
            parent = read_manifest(current).get("parent")
        except DemocliError:
            break
        if not isinstance(parent, dict) or not isinstance(parent.get("path"), str):
            break
        current = (current / parent["path"]).resolve()
        if current in seen or current == root:
            break
        seen.append(current)
    return seen


@dataclass(frozen=True)
class ResolvedContract:
    contract: Contract
    text: str
    source: str  # where it came from, for messages


def resolve_contract(
    inp: Input, given: Path | None, new_contract: bool, input_path: Path | None = None
) -> ResolvedContract:
    """--contract PATH, else the input version's frozen contract, else IN/contract.yaml (DESIGN §1).

    IN is the folder the user named (``input_path``); a reader may have found its data below it.
    """
    recorded = inp.root / "contract.yaml" if inp.manifest is not None else None
    if given is not None:
        contract = load_contract(given)
        if recorded is not None and recorded.is_file() and not new_contract:
            frozen = load_contract(recorded)
            if frozen.sha256 != contract.sha256:
                raise UsageError(
                    f"{given} differs from the contract recorded in {inp.root} ({frozen.name} {frozen.version})",
                    hint="pass --new-contract to check this version against the new contract",
                )
        return ResolvedContract(contract, Path(given).read_text(encoding="utf-8"), str(given))
    candidates = [recorded] if recorded is not None else []
    if input_path is not None and Path(input_path).is_dir():
        candidates.append(Path(input_path) / "contract.yaml")
    candidates.append(inp.root / "contract.yaml")
    for candidate in candidates:
        if candidate.is_file():
            return ResolvedContract(load_contract(candidate), candidate.read_text(encoding="utf-8"), str(candidate))
    raise UsageError(
        f"no contract for {inp.root}: pass --contract PATH or put a contract.yaml in the folder",
        hint="democli contract check FILE checks one; contracts/ has a reference",
    )


def run_map(fn: EpisodeFn, context: Any, refs: Sequence[Any], run: RunOptions, on_failure: OnFailure) -> list[Result]:
    """Map fn over refs on the chosen executor; results in the order of refs, worker failures
    turned into results by on_failure."""
    return list(run_map_ordered(fn, context, refs, run, on_failure))


def run_map_ordered(
    fn: EpisodeFn,
    context: Any,
    refs: Sequence[Any],
    run: RunOptions,
    on_failure: OnFailure,
    kept: KeptExecutor | None = None,
) -> Iterator[Result]:
    """Like run_map, but yield results one by one in the order of refs, as soon as each one's
    predecessors are in: a reduce can fold them in a fixed order (deterministic floating-point
    sums) without holding every partial result at once. Only results that arrived ahead of a
    slower predecessor are buffered. ``kept``: map on the run's executor instead of a new one."""
    root = getattr(context, "root", None)
    refused = {} if run.follow_symlinks else outside_links(root, refs, run)
    if root is not None:  # this run's verdict on each file replaces an earlier run's in this process
        for index, item in enumerate(refs):
            ref = _first_ref(item)
            if ref is not None:
                path = os.path.abspath(os.path.join(root, ref.path))
                (_REFUSED_LINKS.add if index in refused else _REFUSED_LINKS.discard)(path)
    if not refused:
        yield from _map_ordered(fn, context, refs, run, on_failure, kept)
        return
    # Refused in the driver, before any worker opens them; the others keep their places.
    results = _map_ordered(fn, context, [r for i, r in enumerate(refs) if i not in refused], run, on_failure, kept)
    for index, ref in enumerate(refs):
        yield on_failure(ref, refused[index]) if index in refused else next(results)
    for _ in results:
        pass


def _map_ordered(
    fn: EpisodeFn, context: Any, refs: Sequence[Any], run: RunOptions, on_failure: OnFailure, kept: KeptExecutor | None
) -> Iterator[Result]:
    limits = run.limits
    pending: dict[int, Result] = {}
    following = 0
    if run.progress:
        run.progress(0, len(refs))
    workers = pool_size(run.workers, refs, getattr(context, "root", None), getattr(context, "pool_bytes", None))
    opened = (
        contextlib.nullcontext(kept.get())
        if kept is not None
        else get_executor(run.executor, workers, limits, run.ray_address)
    )
    with opened as executor:
        for done, (index, result) in enumerate(executor.map(fn, refs, context), start=1):
            pending[index] = on_failure(refs[index], result) if isinstance(result, Failure) else result
            crash_point("result")
            if run.progress:
                run.progress(done, len(refs))
            while following in pending:
                yield pending.pop(following)
                following += 1


def pool_size(requested: int, items: Sequence[Any], root: str | None, bytes_per_worker: int | None) -> int:
    """How many worker processes a map over ``items`` starts, decided here for every stage: 0
    (in-process) only when asked (``-j 0``); else no more than the items and, when the stage's
    context says how many bytes of input repay a worker's start (``pool_bytes``: a spawned worker
    imports democli and reads the dataset's metadata again), no more than the distinct files the
    items are read from (under ``root``) hold, and at least one: a small input is read by one
    worker, under the same limits, instead of paying for ``-j N``. Items that name no episode
    file, and stages that state no ``pool_bytes`` (their work per byte differs: export encodes
    images), keep the workers asked for."""
    if requested <= 0 or not items:
        return 0
    workers = min(requested, len(items))
    if workers <= 1 or root is None or not bytes_per_worker:
        return workers
    seen: set[str] = set()
    total = 0
    for item in items:
        ref = _first_ref(item)
        if ref is None:
            return workers
        if ref.path in seen:
            continue
        seen.add(ref.path)
        try:
            total += os.stat(os.path.join(root, ref.path)).st_size
        except OSError:
            continue
        if total >= workers * bytes_per_worker:
            return workers
    return max(1, min(workers, total // bytes_per_worker))


class KeptExecutor:
    """One executor for every map of a run (``Stage.keep_executor``): started at the first map
    with the run's workers (a local pool starts them as items need them) and closed by
    ``close`` when the run ends; the workers of one map take the next map's function and
    context (``executors.local``). Maps on it run one after another, never two at once."""

    def __init__(self, run: RunOptions):
        self.run = run
        self.executor: Any = None

    def get(self) -> Any:
        if self.executor is None:
            run = self.run
            self.executor = get_executor(run.executor, max(run.workers, 0), run.limits, run.ray_address)
        return self.executor

    def close(self) -> None:
        if self.executor is not None:
            self.executor.close()
            self.executor = None


# Episode files refused by outside_links in this process: write_version will not link them into an
# output either (a stage may keep an episode it could not read, e.g. split assigns it by id alone).
_REFUSED_LINKS: set[str] = set()


def outside_links(root: str | None, refs: Sequence[Any], run: RunOptions) -> dict[int, Failure]:
    """Refs of a version whose file resolves to outside it (a symbolic link, or a folder that is
    one), as Failures: not read unless --follow-symlinks.

    A link that a version vouches for is read: democli itself links a version's files to the
    parent's (a "reference", where the filesystem has no hard links), and a file whose content
    matches the hash recorded in the manifest reveals nothing the manifest's author did not know.
    """
    # A raw folder's episode files were already sorted by open_input, which leaves out (and
    # validate reports, F108) the links that lead outside unless --follow-symlinks.
    if root is None or not refs or not os.path.isfile(os.path.join(root, MANIFEST)):
        return {}
    real_root = os.path.realpath(root)
    recorded: dict[str, Any] | None = None
    refused: dict[int, Failure] = {}
    for index, item in enumerate(refs):
        ref = _first_ref(item)
        if ref is None:
            continue
        real = os.path.realpath(os.path.join(root, ref.path))
        if real.startswith(real_root + os.sep):
            continue
        if recorded is None:
            recorded = _recorded_hashes(Path(root))
        if not _vouched(recorded, ref, Path(real), run):
            refused[index] = Failure(
                "symlink",
                f"{ref.path} is a symbolic link to a file outside {root}; "
                "not followed (pass --follow-symlinks to follow it)",
            )
    return refused


def _first_ref(item: Any) -> EpisodeRef | None:
    """An item is one episode, or a unit of episodes sharing one file (validate's TFRecord shard)."""
    if isinstance(item, tuple) and item:
        item = item[0]
    return item if isinstance(item, EpisodeRef) else None


def _recorded_hashes(root: Path) -> dict[str, Any]:
    """What a version's manifest vouches for: episode id -> hash, and sidecar path -> sha256."""
    try:
        manifest = read_manifest(root) if (root / MANIFEST).is_file() else {}
    except DemocliError:
        manifest = {}
    return {
        "episodes": {e["id"]: e.get("hash") for e in manifest.get("episodes", [])},
        "sidecars": dict(manifest.get("sidecars", {})),
    }


def _vouched(recorded: dict[str, Any], ref: EpisodeRef, real: Path, run: RunOptions) -> bool:
    from democli.cache import ResultCache
    from democli.version import file_hash

    if not real.is_file():
        return False
    if ref.locator is None:
        want = recorded["episodes"].get(ref.id)
        return want is not None and ResultCache(run.cache_dir).file_hash(real, file_hash) == want
    want = recorded["sidecars"].get(ref.path)
    return want is not None and sha256_file(real) == want


CARRIED = ("splits.json", "stats.json", "quality.json")  # describe episodes; follow them downstream
CARRIED_DIRS = ("annotations",)


@dataclass
class VersionPlan:
    """Everything a stage decided about its output version; write_version turns it into files.

    ``files`` maps a path inside OUT to an existing file brought in by link (never copied);
    ``sidecars`` maps a path to JSON-able data (written canonically), str or bytes. Sidecars
    of the input named in CARRIED are carried unless the stage writes its own, and
    removed.json never is (DESIGN §2).
    """

    stage: str
    options: dict[str, Any]
    name: str
    contract: ResolvedContract
    episodes: list[dict[str, Any]]
    files: dict[str, Path]
    sidecars: dict[str, Any]
    parent: dict[str, str] | None = None


def parent_ref(inp: Input, out: Path) -> dict[str, str] | None:
    """The input version as the output's parent: its path relative to OUT and its manifest hash."""
    if inp.manifest is None:
        return None
    rel = os.path.relpath(inp.root.resolve(), Path(os.path.abspath(out)))
    return {"path": Path(rel).as_posix(), "sha256": sha256_file(inp.root / MANIFEST)}


def carried_sidecars(inp: Input) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    if inp.manifest is None:
        return out
    for rel in inp.manifest.get("sidecars", {}):
        top = rel.split("/", 1)[0]
        if rel in CARRIED or top in CARRIED_DIRS:
            out[rel] = read_sidecar(inp.root, rel)
    return out


@overload
def open_stage(
    stage: str,
    input_path: Path,
    out: Path | None,
    *,
    contract: Path | None,
    new_contract: bool,
    run: RunOptions,
    input_format: str = ...,
    version_needed: bool = ...,
    contract_optional: Literal[False] = ...,
    version_always: bool = ...,
) -> tuple[Input, ResolvedContract]: ...


@overload
def open_stage(
    stage: str,
    input_path: Path,
    out: Path | None,
    *,
    contract: Path | None,
    new_contract: bool,
    run: RunOptions,
    input_format: str = ...,
    version_needed: bool = ...,
    contract_optional: bool,
    version_always: bool = ...,
) -> tuple[Input, ResolvedContract | None]: ...


def open_stage(
    stage: str,
    input_path: Path,
    out: Path | None,
    *,
    contract: Path | None,
    new_contract: bool,
    run: RunOptions,
    input_format: str = "auto",
    version_needed: bool = True,
    contract_optional: bool = False,
    version_always: bool = False,
) -> tuple[Input, ResolvedContract | None]:
    """What every stage does first: refuse an -o inside the input or its lineage, open the input,
    require a version folder when it writes one (``version_always``: even when it only reports),
    and resolve the contract (``contract_optional``: a raw folder without one gives None)."""
    from democli.formats import open_input

    check_output(input_path, out)
    inp = open_input(Path(input_path), input_format, follow_symlinks=run.follow_symlinks)
    if version_always or (out is not None and version_needed):
        require_version(inp, stage)
    try:
        resolved = resolve_contract(inp, contract, new_contract, Path(input_path))
    except UsageError:
        if not contract_optional or contract is not None or inp.manifest is not None:
            raise
        return inp, None
    _check_rule_overrides(resolved)
    return inp, resolved


def _check_rule_overrides(resolved: ResolvedContract) -> None:
    from democli.checks import REGISTRY
    from democli.errors import ContractError

    c = resolved.contract
    for code in c.rules:
        if code not in REGISTRY:
            raise ContractError(
                f"no rule {code}",
                path=resolved.source,
                line=c.line_of(f"rules.{code}"),
                field=f"rules.{code}",
                hint="democli rules lists the codes",
            )


def require_version(inp: Input, stage: str) -> None:
    if inp.manifest is None:
        raise UsageError(
            f"{stage} -o needs a version folder as input; {inp.root} has no dataset.json",
            hint=f"make one first: democli validate {inp.root} -o VERSION",
        )


def _parent_sources(out: Path, plan: VersionPlan) -> dict[str, Path]:
    """The parent's files under sources/ (multi-episode sources and the reader metadata beside them,
    such as an RLDS dataset_info.json): linked into every later version, so a reader can open it."""
    if plan.parent is None:
        return {}
    parent = Path(os.path.normpath(Path(os.path.abspath(out)) / plan.parent["path"]))
    try:
        sidecars = read_manifest(parent).get("sidecars", {})
    except DemocliError:
        return {}
    return {rel: parent / rel for rel in sidecars if rel.startswith("sources/") and (parent / rel).is_file()}


def write_version(out: Path, plan: VersionPlan, force: bool) -> list[Path]:
    """Write the planned version atomically; returns leftover temp folders that were cleaned."""
    import json

    files = dict(plan.files)
    files.update({rel: src for rel, src in _parent_sources(out, plan).items() if rel not in files})
    for _rel, src in sorted(files.items()):
        if os.path.abspath(src) in _REFUSED_LINKS:
            raise InputError(
                f"{src} is a symbolic link to a file outside the input; it is not linked into {out}",
                hint="pass --follow-symlinks to follow it, or replace the link with the file",
            )
    with VersionWriter(out, force=force) as writer:
        for rel, src in sorted(files.items()):
            writer.add_episode_file(src, rel)
        writer.write_text("contract.yaml", plan.contract.text)
        for rel, data in sorted(plan.sidecars.items()):
            if isinstance(data, bytes):
                writer.write_bytes(rel, data)
            elif isinstance(data, str):
                writer.write_text(rel, data)
            else:
                writer.write_json(rel, json.loads(json.dumps(data)))
        writer.commit(
            build_manifest(
                name=plan.name,
                contract=plan.contract.contract.info(),
                parent=plan.parent,
                stage={"command": plan.stage, "options": plan.options, "democli": __version__},
                sidecars={},
                episodes=plan.episodes,
            )
        )
        return list(writer.cleaned)


def run_stage(
    stage: Stage[R],
    input_path: Path,
    out: Path | None = None,
    *,
    contract: Path | None = None,
    new_contract: bool = False,
    input_format: str = "auto",
    run: RunOptions | None = None,
    more_inputs: Sequence[Path] = (),
) -> R:
    """Run one stage (``democli.stages.base``) in the order of this module's docstring and return
    its result object, with ``out`` and ``cleaned`` set when it wrote a version. ``more_inputs``:
    the further inputs of a stage that takes several (merge), each opened and checked like IN."""
    run = run or RunOptions()
    kept = KeptExecutor(run) if stage.keep_executor else None
    try:
        opened = []
        for path in (input_path, *more_inputs):
            one, its = open_stage(
                stage.command or stage.name,
                path,
                out,
                contract=contract,
                new_contract=new_contract,
                run=run,
                input_format=input_format,
                version_needed=stage.version_needed,
                contract_optional=stage.contract_optional,
                version_always=stage.version_always,
            )
            opened.append(Opened(Path(path), one, its))
        inp, resolved = opened[0].inp, opened[0].resolved

        def mapper(
            fn: EpisodeFn, context: Any, items: Sequence[Any], on_failure: OnFailure | None = None
        ) -> Iterator[Result]:
            return run_map_ordered(fn, context, items, run, on_failure or stage.on_failure, kept)

        chosen = selection(resolved.contract if resolved is not None else None, run)
        setup = Setup(inp, resolved, Path(input_path), Path(out) if out is not None else None, run, mapper, chosen)
        setup.inputs = opened

        def reader(
            fn: EpisodeFn, context: Any, items: Sequence[Any], on_failure: OnFailure | None = None
        ) -> Iterator[Result]:
            return _unread(stage, setup, mapper(fn, context, items, on_failure), links=False)

        setup.read = reader
        stage.prepare(setup)
        items = stage.items(setup)
        fn = type(stage).map
        results: Iterator[Result] = (
            iter(()) if fn is None or items is None else _unread(stage, setup, mapper(fn, stage.context(setup), items))
        )
        outcome = stage.reduce(setup, results)

        def make(findings: Iterable[Any], checked: int, **sections: Any) -> dict[str, Any]:
            return stage_report(stage.name, resolved.contract if resolved else None, checked, findings, run, **sections)

        report = stage.report(setup, outcome, make)
        report["episodes"].update(episode_flow(outcome.checked, outcome.removals))
        result = stage.result(setup, outcome, report)
        if out is not None:
            written: Any = result  # every stage's result class has out and cleaned
            cleaned = stage.write(setup, outcome, report, result)  # None: the version write
            if cleaned is None:
                cleaned = write_version(Path(out), _plan(stage, setup, outcome, report), run.force)
            written.out = Path(out)
            written.cleaned = cleaned
        return result
    finally:
        if kept is not None:
            kept.close()
        stage.close()


def _unread(stage: Stage[Any], setup: Setup, results: Iterator[Result], links: bool = True) -> Iterator[Result]:
    """Pass the results on; F106 for each failed one, then F108 for each link IN left out (``links``),
    added to ``setup.unread`` sorted by episode (filled once the results are consumed)."""
    from democli.checks import emit
    from democli.pipeline.links import outside_link_findings

    failures = []
    for r in results:
        if r.get("error"):
            failures.append(emit("F106", stage.failure_message(r), episode=r["id"]))
        yield r
    found = failures + (outside_link_findings(setup.inp, setup.input_path) if links else [])
    setup.unread[:] = sorted(setup.unread + found, key=lambda f: f["episode"])


def _plan(stage: Stage[Any], setup: Setup, outcome: Outcome, report: dict[str, Any]) -> VersionPlan:
    """The output version: the kept episodes and their files, the input's carried sidecars (less
    a removed episode's annotation), the stage's own, its report and its removed.json."""
    inp = setup.inp
    gone = {r.episode for r in outcome.removals}
    episodes = outcome.episodes
    if episodes is None:
        episodes = [e for e in inp.version["episodes"] if e["id"] not in gone]
    files = outcome.files
    if files is None:
        files = {e["source"]["path"]: inp.root / e["source"]["path"] for e in episodes}
    sidecars: dict[str, Any] = {
        rel: data
        for rel, data in (carried_sidecars(inp) if stage.descends else {}).items()
        if not (rel.startswith("annotations/") and Path(rel).stem in gone)
    }
    sidecars.update(outcome.sidecars)
    sidecars = {rel: data for rel, data in sidecars.items() if data is not None}  # None: not carried
    command = stage.command or stage.name
    sidecars[f"reports/{command.replace(' ', '-')}.json"] = report
    if stage.removes:
        sidecars["removed.json"] = removed_sidecar(stage.name, outcome.removals)
    name = outcome.name if outcome.name is not None else inp.version["name"]
    assert setup.out is not None and setup.resolved is not None  # -o: a version, which holds its contract
    parent = parent_ref(inp, setup.out) if stage.descends else None
    return VersionPlan(command, outcome.options, name, setup.resolved, episodes, files, sidecars, parent)
