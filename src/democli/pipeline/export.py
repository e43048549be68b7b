"""export: a version folder written as a training format, with splits, train statistics, an
episode map and a dataset card; atomically (a temporary folder beside OUT, renamed when complete).
The stage is ``democli.stages.export.ExportStage``; ``export`` is its option checks and one
``run_stage``.

The map (on the executor) reads each episode's clock, metadata and per-episode statistics;
the stage's reduce refuses an export whose clocks are off ``control_hz``, settles the order
(train, then val, then test, each by id) and the train statistics of every exported vector,
then its write runs the format's writer, whose encode pass is on the same executor and its
workers (``Stage.keep_executor``).
"""

from __future__ import annotations

from pathlib import Path

from democli.errors import UsageError
from democli.exporters import CODECS, canonical, get, names
from democli.exporters import resize as resize_mod
from democli.pipeline import RunOptions, run_stage
from democli.stages.export import CARD_METADATA as CARD_METADATA
from democli.stages.export import EXPORT_MANIFEST as EXPORT_MANIFEST
from democli.stages.export import IMAGE_STAT_FRAMES as IMAGE_STAT_FRAMES
from democli.stages.export import MAX_REFUSED as MAX_REFUSED
from democli.stages.export import SPLIT_ORDER as SPLIT_ORDER
from democli.stages.export import STRUCTURAL as STRUCTURAL
from democli.stages.export import ExportResult as ExportResult
from democli.stages.export import ExportStage
from democli.stages.export import FactsContext as FactsContext
from democli.stages.export import common_drops as common_drops
from democli.stages.export import episode_facts as episode_facts
from democli.stages.export import is_export as is_export
from democli.stages.export import robot_type as robot_type
from democli.stages.export import run_verify as run_verify
from democli.stages.export import source_keys_left_out as source_keys_left_out
from democli.stages.export import _prior_export


def export(
    input_path: Path,
    *,
    to: str,
    out: Path,
    split_layout: str = "single",
    video: bool = False,
    codec: str = "libsvtav1",
    chunk: int = 16,
    history: int = 2,
    verify: bool = False,
    contract: Path | None = None,
    new_contract: bool = False,
    input_format: str = "auto",
    strict: bool = False,
    max_refused: float = MAX_REFUSED,
    card_only: bool = False,
    fps: float | None = None,
    image_size: str | None = None,
    image_fit: str = "pad",
    run: RunOptions | None = None,
) -> ExportResult:
    """Write input_path as format ``to`` into ``out`` (DESIGN §6 export); see docs/export.md.

    An episode off the export clock is refused: left out, with its T finding in the export's
    report (exit 0, as every stage with -o); ``strict`` refuses the whole export instead, and
    so does a share of refused episodes over ``max_refused`` (exit 2: a run must not quietly
    export a fraction of what clean kept). ``card_only``: ``out`` is an existing export of
    input_path; only its card, load_dataset.py and notebook are written again (with the
    options it was exported with)."""
    run = run or RunOptions()
    to = canonical(to)
    if to not in names():
        raise UsageError(f"--to must be one of {', '.join(names())}; got {to!r}")
    exporter = get(to)
    prior = _prior_export(Path(out), to) if card_only else None
    if prior is not None:
        opts = prior.get("options") or {}
        split_layout, video = opts.get("split_layout", split_layout), bool(opts.get("video", video))
        codec, chunk, history = opts.get("codec") or codec, opts.get("chunk", chunk), opts.get("history", history)
        fps = opts.get("fps", fps)
        image_size = opts.get("image_size", image_size)
        image_fit = opts.get("image_fit") or image_fit
    if split_layout not in ("single", "separate"):
        raise UsageError(f"--split-layout must be single or separate; got {split_layout!r}")
    if codec not in CODECS:
        raise UsageError(f"--codec must be one of {', '.join(CODECS)}; got {codec!r}")
    if video and not exporter.video:
        raise UsageError(f"--video is not supported by --to {to}: it stores frames as images", hint="drop --video")
    if chunk < 1 or history < 1:
        raise UsageError("--chunk and --history must be at least 1")
    try:
        size = None if image_size is None else resize_mod.parse_size(image_size)
        resize_mod.place((1, 1), (1, 1), image_fit)
    except ValueError as exc:
        raise UsageError(
            str(exc), hint=f"--image-fit is one of {', '.join(resize_mod.FITS)} (docs/export.md)"
        ) from None
    if verify and exporter.missing():
        raise UsageError(
            f"--verify loads the export with {exporter.consumer}, and {exporter.missing()} is not installed here",
            hint=f"install it with {exporter.install}, or drop --verify",
        )
    stage = ExportStage(
        to=to,
        split_layout=split_layout,
        video=video,
        codec=codec,
        chunk=chunk,
        history=history,
        verify=verify,
        strict=strict,
        max_refused=max_refused,
        prior=prior,
        fps=fps,
        image_size=image_size,
        size=size,
        image_fit=image_fit,
    )
    return run_stage(
        stage, input_path, out, contract=contract, new_contract=new_contract, input_format=input_format, run=run
    )
