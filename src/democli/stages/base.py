"""The Stage protocol: what one stage declares, and what ``pipeline.run_stage`` does with it.

A stage is a subclass of ``Stage`` in ``stages/<stage>.py``. It names

- ``name`` (the command, the report's ``stage``, ``reports/<name>.json``) and what the run
  needs (``version_needed``: -o takes a version folder; ``version_always``: so does a report-only
  run; ``contract_optional``); a subcommand (``annotate auto``) names itself in ``command``: the
  manifest's command, the version-needed message and ``reports/<command, '-' for ' '>.json``,
  while the report's ``stage`` stays ``name``;
- ``prepare(setup)``: check its options against the opened input, before anything is read;
- ``items(setup)`` and ``context(setup)``: what its per-episode function maps over (None: no
  map) and the picklable context a worker gets;
- ``map``: the per-episode function, module-level so a worker can import it, returning one
  dict per item; ``on_failure(item, failure)``: a worker's failure as a result (the default,
  ``{"id", "error", "kind"}``, becomes an F106 finding saying ``unread``);
- ``keep_executor``: True for a stage that maps more than once (its ``map``, then ``setup.map``
  calls, never two at once): the runner keeps one executor for the run, so the workers started
  for the first map run the later ones too (export: the facts pass, then the encode pass);
- ``reduce(setup, results) -> Outcome``: the findings, the ``Removal`` of each episode it
  takes out, its sidecars and report sections, in episode-id order;
- ``result(setup, outcome, report)``: the stage's result object (it has ``out`` and ``cleaned``);
- ``write(setup, outcome, report, result)``: with -o, what the stage writes. The default, None,
  is the runner's version write; a stage that writes something other than a version (export's
  folder) writes it here through the one atomic writer (``version.AtomicFolder``; report's one
  page through ``version.write_file_atomically``), may fill in ``result`` what writing
  learned, and returns the leftover temporary folders it cleaned.

A stage of several inputs (merge) is given the others as ``run_stage(..., more_inputs=[...])``:
the runner opens and checks each one after IN exactly like IN (the same ``check_output`` against
OUT, its version, its own contract), into ``setup.inputs`` (IN first, as ``Opened``). It maps over
them itself with ``setup.read``, which is ``setup.map`` with the F106 of each failed result put
into ``setup.unread`` like the runner's own map; ``descends = False`` says its version has no
single parent and carries none of IN's sidecars.

Everything else is the runner's, in the same order for every stage: the output check, the
input and its contract, the map with the run's limits and progress, the F106 and F108
findings (``setup.unread``), the report with the contract's ``rules:`` and --select/--ignore,
the episodes in / kept / removed by reason, and the atomic version write (unless ``write``
writes another kind of output).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar, Generic, Iterable, Iterator, TypeVar

from democli.contract import Contract
from democli.formats import Input
from democli.formats.episode import EpisodeRef

Result = dict[str, Any]
R = TypeVar("R")  # a stage's result class


@dataclass(frozen=True)
class StageContext:
    """What a stage's per-episode function gets in its worker: the input's root and the
    contract (a stage that needs more subclasses it)."""

    root: str
    contract: Contract


@contextlib.contextmanager
def episode_view(ctx: StageContext, ref: EpisodeRef) -> Iterator[Any]:
    """Open one episode of ``ctx.root`` and view it through the contract (in a worker)."""
    from democli.checks.view import EpisodeView
    from democli.formats import open_episode

    with open_episode(Path(ctx.root), ref, ctx.contract) as episode:
        yield EpisodeView(episode, ctx.contract)


@dataclass(frozen=True)
class Removal:
    """One episode a stage removed, as every removed.json lists it (DESIGN §2)."""

    episode: str
    reason: str  # "finding" (clean), "duplicate" (dedup), "failure" | "score" | "list" (filter)
    message: str
    codes: tuple[str, ...] = ()
    kept: str | None = None  # dedup: the copy that stays
    distance: float | None = None  # dedup: DTW distance to it
    score: float | None = None  # filter, dedup --keep best: the composite score
    metrics: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "episode": self.episode,
            "reason": self.reason,
            "codes": list(self.codes),
            "message": self.message,
            "kept": self.kept,
            "distance": self.distance,
            "score": self.score,
            "metrics": dict(self.metrics),
        }


@dataclass(frozen=True)
class Opened:
    """One input as the runner opened it: the folder as given, the input, its resolved contract."""

    path: Path
    inp: Input
    resolved: Any  # pipeline.ResolvedContract, or None


@dataclass
class Setup:
    """What the runner opened for a stage: the input, its contract, where the output goes and
    the run's options; ``map`` maps another function with the same executor and limits
    (``map(fn, context, items, on_failure=None)`` yields results in the order of items);
    ``selection.keep`` keeps the findings the report keeps, at their severities."""

    inp: Input
    resolved: Any  # pipeline.ResolvedContract, or None for a stage whose contract is optional
    input_path: Path
    out: Path | None
    run: Any  # pipeline.RunOptions
    map: Callable[..., Iterator[Result]]
    selection: Any  # checks.Selection: the contract's rules: and --select/--ignore
    unread: list[dict[str, Any]] = field(default_factory=list)  # F106 / F108 findings, by episode
    inputs: list[Opened] = field(default_factory=list)  # IN, then run_stage's more_inputs
    # read(fn, context, items, on_failure=None): map, with each failed result's F106 into unread
    read: Callable[..., Iterator[Result]] | None = None

    @property
    def contract(self) -> Any:
        return self.resolved.contract if self.resolved is not None else None


@dataclass
class Outcome:
    """What a stage's reduce decided. ``episodes`` / ``files``: the output's manifest entries and
    the files they point at; None keeps the input's entries less the removed episodes."""

    checked: int
    findings: list[Any]
    sections: dict[str, Any] = field(default_factory=dict)  # the stage's own report keys
    removals: list[Removal] = field(default_factory=list)
    # besides reports/<name>.json and removed.json; None: a sidecar of the input not carried
    sidecars: dict[str, Any] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)  # recorded in the manifest's stage
    episodes: list[dict[str, Any]] | None = None
    files: dict[str, Path] | None = None
    name: str | None = None  # the version's name; None: the input version's
    extra: dict[str, Any] = field(default_factory=dict)  # anything the stage's result object needs


class StageResult:
    """The base of a stage's result object: each is a dataclass with ``report`` (the stage's
    report), ``out`` and ``cleaned`` (set by the runner when it wrote), and its own fields;
    ``episodes`` is how many episodes the output keeps, as the report's episodes block counts."""

    report: dict[str, Any]

    @property
    def episodes(self) -> int:
        return int(self.report["episodes"]["kept"])


class Stage(Generic[R]):
    name: ClassVar[str] = ""
    command: ClassVar[str] = ""  # a subcommand's words (annotate auto); "": the name
    version_needed: ClassVar[bool] = True  # with -o, IN must be a version folder
    version_always: ClassVar[bool] = False  # without -o too (merge, annotate import and agreement)
    contract_optional: ClassVar[bool] = False  # a raw folder without a contract runs without one
    removes: ClassVar[bool] = False  # writes removed.json
    descends: ClassVar[bool] = True  # IN is the version's parent, its CARRIED sidecars follow
    keep_executor: ClassVar[bool] = False  # one executor for the map and every setup.map (module docstring)
    unread: ClassVar[str] = "left out"  # what the stage did with an episode it could not read (F106)
    map: ClassVar[Callable[[Any, Any], Result] | None] = None

    def prepare(self, setup: Setup) -> None:
        """Check the options against the opened input, before anything is read or written."""

    def items(self, setup: Setup) -> list[Any] | None:
        return list(setup.inp.refs)

    def context(self, setup: Setup) -> Any:
        return None

    def on_failure(self, item: Any, failure: Any) -> Result:
        return {"id": item.id, "error": failure.message, "kind": failure.kind}

    def failure_message(self, result: Result) -> str:
        return f"reading the episode failed: {result['error']}; {self.unread}"

    def reduce(self, setup: Setup, results: Iterable[Result]) -> Outcome:
        raise NotImplementedError

    def report(self, setup: Setup, outcome: Outcome, make: Callable[..., dict[str, Any]]) -> dict[str, Any]:
        """The report; ``make(findings, checked, **sections)`` is the runner's (selection applied)."""
        return make(outcome.findings, outcome.checked, **outcome.sections)

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> R:
        raise NotImplementedError

    def write(self, setup: Setup, outcome: Outcome, report: dict[str, Any], result: R) -> list[Path] | None:
        """With -o: None lets the runner write the version (``pipeline.write_version``); a stage
        that writes another kind of output writes it here and returns the temp folders cleaned."""
        return None

    def close(self) -> None:
        """Called once the run ends, written or not (scratch files)."""


def link_message(rel: str, root: Path | str | None = None) -> str:
    """F108's message. --follow-symlinks applies to the episode files of HDF5 folders; a LeRobot
    data or video file and an RLDS shard that lead out are never followed (docs/security.md)."""
    from democli.formats.detect import is_hdf5_name

    where = str(root) if root is not None else "the input folder"
    follow = " (pass --follow-symlinks to follow it)" if is_hdf5_name(Path(rel)) else ""
    return f"{rel} is a symbolic link to a file outside {where}; not followed{follow}"


def outside_link_findings(inp: Input, root: Path | str | None = None, *, episodes: bool = True) -> list[dict[str, Any]]:
    """One F108 finding per link ``inp`` left out, sorted by file (the stage's report applies the
    contract's severity).

    ``root`` is the folder as the user named it, for the message (None: "the input folder",
    for reports written into an output, which hold no machine paths). ``episodes=False`` for
    a folder other than IN's (dedup's --against): its ids are not IN's episodes, so the
    finding names the file in its message only.
    """
    from democli.checks import emit

    return [
        emit("F108", link_message(rel, root), episode=eid if episodes else None)
        for eid, rel in sorted(inp.outside_links, key=lambda link: (link[1], link[0]))
    ]


SPLITS = ("train", "val", "test")  # DESIGN §6


def parse_splits(data: bytes | str, path: Path) -> dict[str, str]:
    """A splits.json's episode -> split map (``path`` names it in the error): an input error
    when it is not one, or assigns an episode to anything but train, val or test."""
    import json

    from democli.errors import InputError

    try:
        episodes = json.loads(data)["episodes"]
        if not isinstance(episodes, dict) or not all(v in SPLITS for v in episodes.values()):
            raise ValueError("episodes must map ids to train, val or test")
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path} is not a democli splits.json: {exc}") from None
    return dict(episodes)


def version_splits(inp: Input, needed_for: str, hint: str) -> dict[str, str]:
    """Each episode's split from the version's splits.json, for a stage that needs one: a usage
    error saying what it is ``needed_for`` when there is none, an input error when it is not one."""
    from democli.errors import UsageError
    from democli.version import has_sidecar, read_sidecar

    if inp.manifest is None or not has_sidecar(inp.root, "splits.json"):
        raise UsageError(f"{inp.root} has no splits.json: {needed_for}", hint=hint)
    return parse_splits(read_sidecar(inp.root, "splits.json"), inp.root / "splits.json")
