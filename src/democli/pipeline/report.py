"""report: what a version holds, as numbers (JSON) and one HTML page (docs/report.md).

The stage is ``stages.report.ReportStage``: its map turns each episode into a small partial
in a worker, its reduce folds them in episode-id order into the document, and with -o its
write draws the page into that one file, atomically. Nothing is written into the version.
``show`` (one episode) is ``pipeline.show``'s, named here too.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from democli.pipeline import RunOptions, run_stage
from democli.pipeline.show import ShowResult, show
from democli.stages.report import ReportContext, ReportResult, ReportStage, episode_partial
from democli.visual.document import drop_command, render_json

__all__ = [
    "ReportContext",
    "ReportResult",
    "ShowResult",
    "drop_command",
    "episode_partial",
    "render_json",
    "report",
    "show",
]


def report(
    version: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    new_contract: bool = False,
    force: bool = False,
    run: RunOptions | None = None,
) -> ReportResult:
    """Every figure's numbers for ``version``; with ``out``, the self-contained HTML page too
    (``force``: replace an existing page)."""
    run = replace(run or RunOptions(), force=force)
    return run_stage(ReportStage(), Path(version), out, contract=contract, new_contract=new_contract, run=run)
