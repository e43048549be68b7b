"""validate: every rule on every episode (the map), dataset-level rules (the reduce), a report.

``check_episode`` runs in a worker process; it gets only picklable arguments and returns a
small plain dict, so any executor can run it. Results are cached by content hash.
``ValidateStage`` is the stage: it maps ``check_unit`` and folds the results into the report.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from democli import __version__
from democli.cache import ResultCache
from democli.checks import REGISTRY, EpisodeView, Finding, Selection, finish_dataset, merge_partials, run_rules
from democli.checks.base import SEVERITY_ORDER
from democli.checks.format_level import format_findings
from democli.errors import InputError
from democli.contract import Contract
from democli.report import REPORT_SCHEMA, episode_counts
from democli.formats import READERS, open_episode, open_unit, units
from democli.formats.episode import Episode, EpisodeRef
from democli.stages.base import Outcome, Setup, Stage, StageResult, link_message
from democli.version import file_hash


_FILE_DIGESTS: dict[tuple, str] = {}
POOL_BYTES = 16 << 20  # the last multi-episode source file hashed in this process


@dataclass(frozen=True)
class CheckContext:
    root: str
    contract: Contract
    deep: bool
    cache_dir: str | None
    hashes: bool = True  # hash every episode (a version's manifest, append); a cache always needs them
    # Input bytes that repay a worker's start (pipeline.pool_size): a spawned worker costs ~0.4 CPU s
    # (imports, the dataset's metadata read again), about what 16 MiB of LeRobot data files cost to
    # check (issue 22, bench/peers.py); a smaller input is read by one worker whatever -j asks.
    pool_bytes: int = POOL_BYTES


def check_episode(ctx: CheckContext, ref: EpisodeRef, opened: Episode | None = None) -> dict[str, Any]:
    """Findings (default severities), dataset-rule partials, hash, frames and bytes of one episode.

    The hash is None when ``ctx.hashes`` is false and no cache is used.

    A one-episode file's hash is the file's; an episode inside a multi-episode source (a
    robomimic demo, a LeRobot episode, an RLDS record) is hashed on its arrays, so identical
    content gives an identical hash wherever it sits (DESIGN §2).
    """
    path = Path(ctx.root) / ref.path
    cache = ResultCache(Path(ctx.cache_dir) if ctx.cache_dir else None)
    st = path.stat()
    size = st.st_size
    # A multi-episode source's file hash only keys the cache (the episode is hashed on its
    # arrays): without a cache it is not needed, and with one it is computed once per file
    # per process, not once per episode (2,000 LeRobot episodes share three data files).
    # Without a cache and without a caller that records hashes (a report-only run), no
    # episode is hashed at all: the report carries no hash, and hashing reads every byte.
    hashes = ctx.hashes or cache.enabled  # a cached result must hold its hash for later runs
    if not cache.enabled and (ref.locator is not None or not hashes):
        digest = None
    else:
        ident = (str(path), st.st_size, st.st_mtime_ns, st.st_ino, st.st_dev)
        digest = _FILE_DIGESTS.get(ident) if ref.locator is not None else None
        if digest is None:
            try:
                digest = cache.file_hash(path, file_hash)
            except InputError as exc:  # not a regular file (a FIFO, a device): the episode's F101
                if opened is not None:
                    opened.close()
                return failure_result(ref, "F101", f"cannot open {ref.path}: {_reason(exc)}", digest=None, size=size)
            if ref.locator is not None:
                _FILE_DIGESTS.clear()
                _FILE_DIGESTS[ident] = digest
    if cache.enabled:  # a replaced or damaged video must not reuse the result of the one before
        from democli.formats import companion_files

        companions = [cache.file_hash(Path(ctx.root) / rel, file_hash) for rel in companion_files(Path(ctx.root), ref)]
    else:
        companions = []
    # "stored-bytes": a result cached while a shared file's episode counted its decoded size is not reused
    key = cache.result_key(
        "validate", "stored-bytes", digest, ref.locator, ctx.contract.sha256, __version__, ctx.deep, *companions
    )
    hit = cache.get_result(key)
    if hit is not None:
        if opened is not None:
            opened.close()
        return {**hit, "id": ref.id, "findings": [{**f, "episode": ref.id} for f in hit["findings"]], "cached": True}
    try:
        episode = opened if opened is not None else open_episode(Path(ctx.root), ref, ctx.contract)
    except MemoryError:
        raise
    except Exception as exc:
        code = getattr(exc, "code", "F101")
        findings = [
            Finding(
                code,
                REGISTRY[code].severity,
                ref.id,
                None,
                None,
                f"cannot open {ref.path}{' ' + ref.locator if ref.locator else ''}: {_reason(exc)}",
            )
        ]
        result = {
            "hash": digest if ref.locator is None else None,
            "frames": 0,
            "bytes": size,
            "findings": [f.to_dict() for f in findings],
            "partials": {},
        }
    else:
        with episode:
            view = EpisodeView(episode, ctx.contract, ctx.deep)
            findings, partials = run_rules(view)
            episode_hash = digest if ref.locator is None else (content_hash(episode) if hashes else None)
            result = {
                "hash": episode_hash,
                "frames": int(view.frames or 0),
                "bytes": size if ref.locator is None else _episode_bytes(episode, size),
                "findings": [f.to_dict() for f in findings],
                "partials": partials,
            }
    cache.put_result(key, {**result, "findings": [{**f, "episode": None} for f in result["findings"]]})
    return {**result, "id": ref.id, "cached": False}


def check_unit(ctx: CheckContext, unit: tuple[EpisodeRef, ...]) -> dict[str, Any]:
    """One map unit: a file's episode, a run of episodes of one file (``formats.units``), or every
    record of a TFRecord shard read in one pass."""
    if READERS[unit[0].format].open_many is None:  # each opened as alone: one's failure is its own
        return {"id": unit[0].id, "results": [check_episode(ctx, ref) for ref in unit]}
    results, done = [], set()
    try:
        for episode in open_unit(Path(ctx.root), list(unit), ctx.contract):
            error = getattr(episode, "error", None)
            if error is not None:  # one bad record; the shard's framing still holds
                results.append(
                    failure_result(
                        episode.ref,
                        getattr(error, "code", "F101"),
                        f"cannot read {episode.ref.path} record {episode.ref.locator}: {_reason(error)}",
                        digest=None,
                        size=0,
                    )
                )
            else:
                results.append(check_episode(ctx, episode.ref, episode))
            done.add(episode.ref.id)
    except MemoryError:
        raise
    except Exception as exc:  # past a broken length the rest of the shard cannot be reached
        code = getattr(exc, "code", "F101")
        for rest in unit:
            if rest.id not in done:
                results.append(
                    failure_result(
                        rest,
                        code,
                        f"cannot read {rest.path} record {rest.locator}: {_reason(exc)}",
                        digest=None,
                        size=0,
                    )
                )
    return {"id": unit[0].id, "results": results}


def content_hash(episode: Episode) -> str:
    """xxh3-128 over every presented array (path, dtype, shape, bytes) and the metadata, in path order."""
    import numpy as np
    import xxhash

    h = xxhash.xxh3_128()
    parts = getattr(episode, "content_parts", None)
    if parts is not None:
        for name, value in parts():
            h.update(name.encode("utf-8") + b"\0")
            if isinstance(value, list):
                for v in value:
                    h.update(len(v).to_bytes(8, "little") + v)
            else:
                arr = np.ascontiguousarray(value)
                h.update(f"{arr.dtype.str}{arr.shape}".encode() + arr.tobytes())
    else:
        for path in sorted(episode.arrays):
            info = episode.arrays[path]
            h.update(f"{path}\0{info.dtype}{info.shape}".encode("utf-8"))
            if info.compression == "video":  # the segment's encoded packets, from the container index
                from democli.formats.video import segment_parts

                for v in segment_parts(episode, path):
                    h.update(len(v).to_bytes(8, "little") + v)
                continue
            arr = np.ascontiguousarray(episode.read(path))
            h.update(arr.tobytes())
    h.update((episode.metadata_raw or "").encode("utf-8"))
    return f"xxh3_128:{h.hexdigest()}"


def _episode_bytes(episode: Episode, file_size: int) -> int:
    """An episode inside a multi-episode file: its bytes on disk as its reader counts them (its share
    of the files it is read from), else the file's size. Never a decoded size."""
    return episode.stored_bytes if episode.stored_bytes is not None else file_size


def _reason(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def failure_result(ref: EpisodeRef, code: str, message: str, *, digest: str | None, size: int) -> dict[str, Any]:
    f = Finding(code, REGISTRY[code].severity, ref.id, None, None, message)
    return {
        "id": ref.id,
        "hash": digest,
        "frames": 0,
        "bytes": size,
        "findings": [f.to_dict()],
        "partials": {},
        "cached": False,
    }


class ReportBuilder:
    """The JSON report of DESIGN §5, folded from per-episode results as they stream in.

    It keeps the findings and one merged partial per dataset rule, never the results, so a
    run's memory does not grow with the episodes' partials (a key's ranges, frame digests)."""

    def __init__(self) -> None:
        self.findings: list[Finding] = []
        self.merged: dict[str, object] = {}
        self.checked = 0
        self.cached = 0

    def add(self, result: dict[str, Any]) -> None:
        self.checked += 1
        self.cached += bool(result.get("cached"))
        self.findings.extend(Finding.from_dict(f) for f in result["findings"])
        merge_partials(self.merged, result.get("partials", {}))

    def report(
        self,
        contract: Contract,
        selection: Selection,
        input_format: str,
        facts: dict | None = None,
        extra: Iterable[Finding] = (),
    ) -> dict[str, Any]:
        """``extra``: findings made outside the rules' map (duplicates of an existing dataset)."""
        findings = [*self.findings, *finish_dataset(self.merged, contract), *format_findings(facts), *extra]
        findings = selection.apply(findings)
        counts: dict[str, int] = {}
        for f in findings:
            counts[f.code] = counts.get(f.code, 0) + 1
        rows = [f.to_dict() for f in findings]
        return {
            "schema": REPORT_SCHEMA,
            "democli": __version__,
            "stage": "validate",
            "contract": contract.info(),
            "input_format": input_format,
            "episodes": episode_counts(rows, self.checked),
            "counts": dict(sorted(counts.items())),
            "findings": rows,
        }


def worst_severity(report: dict[str, Any]) -> str | None:
    worst = None
    for f in report["findings"]:
        if worst is None or SEVERITY_ORDER[f["severity"]] > SEVERITY_ORDER[worst]:
            worst = f["severity"]
    return worst


# -- the stage ---------------------------------------------------------------------------------


@dataclass
class ValidateResult(StageResult):
    report: dict[str, Any]
    out: Path | None
    input_format: str
    cached: int
    cleaned: list[Path] = field(default_factory=list)
    episode_facts: list[dict[str, Any]] = field(default_factory=list)  # id, hash (None unless hashed), frames, bytes


class ValidateStage(Stage[ValidateResult]):
    """Every rule on every episode; with -o, the first version folder (IN may be raw data).

    A unit of the map is one episode, a run of consecutive episodes of one file (a LeRobot v3.0
    data file's window), or every record of a TFRecord shard (it cannot seek to one); results
    are folded into the report as they arrive, only each episode's facts kept.
    ``duplicates(setup)``: the Q304 findings of IN against an existing version (--against)."""

    name = "validate"
    version_needed = False
    map = check_unit

    def __init__(
        self,
        deep: bool = False,
        hashes: bool = True,
        duplicates: Callable[[Setup], list[Finding]] | None = None,
    ) -> None:
        self.deep, self.hashes, self.duplicates = deep, hashes, duplicates

    def items(self, setup: Setup) -> list[Any]:
        return list(units(setup.inp.refs, setup.inp.root))

    def context(self, setup: Setup) -> CheckContext:
        cache = str(setup.run.cache_dir) if setup.run.cache_dir is not None else None
        self.root = setup.inp.root
        return CheckContext(str(setup.inp.root), setup.contract, self.deep, cache, self.hashes)

    def on_failure(self, item: Any, failure: Any) -> dict[str, Any]:
        results = []
        for ref in item:
            path = self.root / ref.path
            try:
                size = path.stat().st_size
                digest = file_hash(path) if ref.locator is None and self.hashes else None
            except OSError:
                size, digest = 0, None
            where = f"{ref.path}{' ' + ref.locator if ref.locator else ''}"
            message = f"reading {where} failed: {failure.message} ({failure.kind})"
            results.append(failure_result(ref, "F106", message, digest=digest, size=size))
        return {"id": item[0].id, "results": results}

    def reduce(self, setup: Setup, results: Iterable[dict[str, Any]]) -> Outcome:
        inp = setup.inp
        builder, facts = ReportBuilder(), []
        links = [
            failure_result(EpisodeRef(eid, rel), "F108", link_message(rel, setup.input_path), digest=None, size=0)
            for eid, rel in inp.outside_links
        ]
        for r in itertools.chain((r for u in results for r in u["results"]), links):
            builder.add(r)
            facts.append((r["id"], r["hash"], r["frames"], r["bytes"]))  # a tuple: a quarter of a dict's size
        facts.sort(key=lambda f: f[0])
        extra = self.duplicates(setup) if self.duplicates is not None else []
        options = {
            "deep": self.deep,
            "select": list(setup.run.select),
            "ignore": list(setup.run.ignore),
            "input_format": inp.format,
        }
        outcome = Outcome(builder.checked, extra, options=options, extra={"builder": builder, "facts": facts})
        if setup.out is not None:
            self._plan(setup, outcome, facts)
        return outcome

    def report(self, setup: Setup, outcome: Outcome, make: Callable[..., dict[str, Any]]) -> dict[str, Any]:
        builder: ReportBuilder = outcome.extra["builder"]
        return builder.report(setup.contract, setup.selection, setup.inp.format, setup.inp.facts, outcome.findings)

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> ValidateResult:
        result = ValidateResult(report, None, setup.inp.format, outcome.extra["builder"].cached)
        result.episode_facts = [dict(zip(("id", "hash", "frames", "bytes"), f)) for f in outcome.extra["facts"]]
        return result

    def _plan(self, setup: Setup, outcome: Outcome, facts: list[tuple[Any, ...]]) -> None:
        """The first version: each episode file linked under episodes/, a multi-episode source
        once under sources/ (episodes point into it), with the reader metadata it needs."""
        inp, input_path = setup.inp, setup.input_path
        by_id = {f[0]: f for f in facts}
        outcome.name = (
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
                rel = f"sources/{ref.path}"
            files[rel] = inp.root / ref.path
            _, digest, frames, size = by_id[ref.id]
            source = {"path": rel, "locator": ref.locator}
            episodes.append({"id": ref.id, "source": source, "hash": digest, "frames": frames, "bytes": size})
        if inp.manifest is None:
            for rel in inp.support:  # the metadata a foreign layout needs to be read again from sources/
                files[f"sources/{rel}"] = inp.root / rel
        elif (inp.root / "sources").is_dir():
            for p in sorted((inp.root / "sources").rglob("*")):
                if p.is_file():
                    files[p.relative_to(inp.root).as_posix()] = p
        outcome.episodes, outcome.files = episodes, files
