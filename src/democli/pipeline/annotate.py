"""annotate: machine proposals, Label Studio export and import, inter-annotator agreement.

Annotations live in ``annotations/<episode_id>.json`` sidecars (docs/annotations.md); the
episode files are never touched. ``auto`` and ``import`` write a new version (episodes
linked, every sidecar carried, the annotations rewritten); ``export`` writes a Label Studio
import folder; ``agreement`` only reads. Each subcommand is a stage in ``stages/annotate.py``
run by ``run_stage``.
"""

from __future__ import annotations

from pathlib import Path

from democli.pipeline import RunOptions, run_stage
from democli.stages.annotate import AgreementResult as AgreementResult
from democli.stages.annotate import AgreementStage, AutoStage, ImportStage, LabelStudioStage
from democli.stages.annotate import AnnotateResult as AnnotateResult


def auto(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    new_contract: bool = False,
    run: RunOptions | None = None,
) -> AnnotateResult:
    """Machine proposals for every episode of a version; with ``out``, a version carrying them."""
    return run_stage(AutoStage(), input_path, out, contract=contract, new_contract=new_contract, run=run)


def import_label_studio(
    input_path: Path,
    export_file: Path,
    *,
    out: Path | None = None,
    adjudicator: str | None = None,
    contract: Path | None = None,
    new_contract: bool = False,
    run: RunOptions | None = None,
) -> AnnotateResult:
    """Merge a Label Studio JSON export into the version's sidecars, one entry per annotator."""
    stage = ImportStage(Path(export_file), adjudicator)
    return run_stage(stage, input_path, out, contract=contract, new_contract=new_contract, run=run)


def agreement(
    input_path: Path,
    *,
    contract: Path | None = None,
    new_contract: bool = False,
    tolerance: int | None = None,
    threshold: float | None = None,
) -> AgreementResult:
    """Cohen's kappa and raw agreement of the annotators' success labels, against the threshold."""
    stage = AgreementStage(tolerance, threshold)
    return run_stage(stage, input_path, None, contract=contract, new_contract=new_contract)


def export_label_studio(
    input_path: Path,
    *,
    out: Path,
    url_prefix: str = "/data/local-files/?d=",
    video: bool = True,
    contract: Path | None = None,
    new_contract: bool = False,
    run: RunOptions | None = None,
) -> AnnotateResult:
    """tasks.json, labeling_config.xml and videos/<id>.mp4 for a Label Studio project."""
    stage = LabelStudioStage(url_prefix, video)
    return run_stage(stage, input_path, out, contract=contract, new_contract=new_contract, run=run)
