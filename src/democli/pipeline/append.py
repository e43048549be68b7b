"""append: add a validated batch of new episodes to an existing version.

Only the new episodes are read (the cache makes re-validation free for files seen before);
the version's episodes are linked as they are, its splits and statistics carried, so a
later ``split`` keeps every existing assignment and assigns only the new groups.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from democli.errors import InputError, UsageError
from democli.formats import open_input
from democli.pipeline import (
    RunOptions,
    VersionPlan,
    carried_sidecars,
    check_output,
    open_stage,
    parent_ref,
    write_version,
)
from democli.pipeline.validate import validate


@dataclass
class AppendResult:
    report: dict[str, Any]
    out: Path
    added: list[str]
    cleaned: list[Path] = field(default_factory=list)


def append(
    version: Path,
    batch: Path,
    *,
    out: Path,
    id_prefix: str = "",
    contract: Path | None = None,
    new_contract: bool = False,
    run: RunOptions | None = None,
) -> AppendResult:
    run = run or RunOptions()
    check_output(batch, out)
    base, resolved = open_stage(
        "append", version, out, contract=contract, new_contract=new_contract, run=replace(run, follow_symlinks=False)
    )
    if id_prefix and ("/" in id_prefix or "\x00" in id_prefix or id_prefix.startswith(".")):
        raise UsageError(f"--id-prefix {id_prefix!r} must be usable in a file name")
    checked = validate(
        Path(batch),
        contract=Path(resolved.source) if contract is None else contract,
        new_contract=True,
        hashes=True,
        follow_symlinks=run.follow_symlinks,
        run=run,
    )  # the new manifest entries need them
    # Every new episode joins, findings and all, as with validate -o: clean decides what goes.
    report = {**checked.report, "stage": "append"}
    fresh = open_input(Path(batch), follow_symlinks=run.follow_symlinks)
    existing = {e["id"] for e in base.version["episodes"]}
    episodes = [dict(e) for e in base.version["episodes"]]
    files = {e["source"]["path"]: base.root / e["source"]["path"] for e in base.version["episodes"]}
    results = {r["id"]: r for r in checked.episode_facts}
    added = []
    for ref in fresh.refs:
        if ref.locator is not None:
            raise InputError(
                f"{batch}: append takes one-episode files; {ref.path} holds several episodes",
                hint=f"validate the batch into a version first: democli validate {batch} -o BATCH_V1",
            )
        new_id = f"{id_prefix}{ref.id}"
        if new_id in existing:
            raise InputError(
                f"episode id {new_id!r} is already in {version}",
                hint="pass --id-prefix (e.g. --id-prefix batch2__) to keep the new ids apart",
            )
        rel = f"episodes/{new_id}.h5"
        files[rel] = fresh.root / ref.path
        facts = results[ref.id]
        episodes.append(
            {
                "id": new_id,
                "source": {"path": rel, "locator": None},
                "hash": facts["hash"],
                "frames": facts["frames"],
                "bytes": facts["bytes"],
            }
        )
        added.append(new_id)
    sidecars: dict[str, Any] = dict(carried_sidecars(base))
    sidecars["reports/append.json"] = report
    plan = VersionPlan(
        "append",
        {"id_prefix": id_prefix},
        base.version["name"],
        resolved,
        episodes,
        files,
        sidecars,
        parent_ref(base, Path(out)),
    )
    cleaned = write_version(Path(out), plan, run.force)
    return AppendResult(report, Path(out), added, cleaned)
