"""validate: check every episode of an input; with -o, write the first version folder."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from democli.checks import Finding
from democli.errors import UsageError
from democli.formats import open_input
from democli.pipeline import RunOptions, Setup, require_version, run_stage
from democli.stages.validate import ValidateResult as ValidateResult
from democli.stages.validate import ValidateStage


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

    def duplicates(setup: Setup) -> list[Finding]:
        """Findings for input episodes that duplicate an episode of ``against`` (never within the input)."""
        from democli.pipeline.dedup import dedup

        assert against is not None
        report = dedup(
            Path(input_path),
            against=against,
            contract=Path(setup.resolved.source),
            input_format=input_format,
            new_contract=True,
            run=run,
        ).report
        return [Finding.from_dict(f) for f in report["findings"] if f["code"] == "Q304"]

    stage = ValidateStage(deep, hashes, duplicates if against is not None else None)
    return run_stage(
        stage, input_path, out, contract=contract, new_contract=new_contract, input_format=input_format, run=run
    )
