"""append: a validated batch of new episodes added to an existing version.

Only the new episodes are read (the cache makes re-validation free for files seen before);
the version's episodes are linked as they are, its splits and statistics carried, so a
later ``split`` keeps every existing assignment and assigns only the new groups. The stage
maps nothing itself: ``check(setup)`` is validate's run over the batch, whose report it takes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from democli.errors import InputError, UsageError
from democli.formats import open_input
from democli.stages.base import Outcome, Setup, Stage, StageResult


@dataclass
class AppendResult(StageResult):
    report: dict[str, Any]
    out: Path
    added: list[str]
    cleaned: list[Path] = field(default_factory=list)


class AppendStage(Stage[AppendResult]):
    """Every episode of ``batch`` joins the version, findings and all, as with validate -o:
    clean decides what goes. ``check(setup)`` validates the batch, with each episode's hash."""

    name = "append"

    def __init__(
        self, batch: Path, check: Callable[[Setup], Any], id_prefix: str = "", follow_symlinks: bool = False
    ) -> None:
        self.batch, self.check, self.id_prefix, self.follow_symlinks = Path(batch), check, id_prefix, follow_symlinks

    def prepare(self, setup: Setup) -> None:
        p = self.id_prefix
        if p and ("/" in p or "\x00" in p or p.startswith(".")):
            raise UsageError(f"--id-prefix {p!r} must be usable in a file name")

    def items(self, setup: Setup) -> None:
        return None

    def reduce(self, setup: Setup, results: Iterable[dict[str, Any]]) -> Outcome:
        base, batch = setup.inp, self.batch
        checked = self.check(setup)  # the new manifest entries need their hashes
        fresh = open_input(batch, follow_symlinks=self.follow_symlinks)  # the version's run never follows
        existing = {e["id"] for e in base.version["episodes"]}
        episodes = [dict(e) for e in base.version["episodes"]]
        files = {e["source"]["path"]: base.root / e["source"]["path"] for e in base.version["episodes"]}
        facts = {r["id"]: r for r in checked.episode_facts}
        added = []
        for ref in fresh.refs:
            if ref.locator is not None:
                raise InputError(
                    f"{batch}: append takes one-episode files; {ref.path} holds several episodes",
                    hint=f"validate the batch into a version first: democli validate {batch} -o BATCH_V1",
                )
            new_id = f"{self.id_prefix}{ref.id}"
            if new_id in existing:
                raise InputError(
                    f"episode id {new_id!r} is already in {setup.input_path}",
                    hint="pass --id-prefix (e.g. --id-prefix batch2__) to keep the new ids apart",
                )
            rel = f"episodes/{new_id}.h5"
            files[rel] = fresh.root / ref.path
            f = facts[ref.id]
            source = {"path": rel, "locator": None}
            episodes.append(
                {"id": new_id, "source": source, "hash": f["hash"], "frames": f["frames"], "bytes": f["bytes"]}
            )
            added.append(new_id)
        report = checked.report
        return Outcome(
            report["episodes"]["checked"],
            report["findings"],
            options={"id_prefix": self.id_prefix},
            episodes=episodes,
            files=files,
            extra={"report": report, "added": added},
        )

    def report(self, setup: Setup, outcome: Outcome, make: Callable[..., dict[str, Any]]) -> dict[str, Any]:
        return {**outcome.extra["report"], "stage": "append"}  # validate's, selection applied

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> AppendResult:
        assert setup.out is not None
        return AppendResult(report, setup.out, outcome.extra["added"])
