"""democli export"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from democli.cli import common
from democli.cli.app import app


@app.command()
@common.stage_options("export")
def export(
    input: Path = typer.Argument(..., help="A version folder (splits.json and stats.json are carried)."),
    to: str = typer.Option(
        ...,
        "--to",
        metavar="lerobot|rlds|robomimic|act|diffusion-policy",
        help="The training format to write: LeRobot v3.0, RLDS, robomimic, ACT or Diffusion Policy.",
    ),
    out: Path = typer.Option(..., "-o", "--out", help="The export folder to write."),
    split_layout: str = typer.Option(
        "single",
        "--split-layout",
        metavar="single|separate",
        help="single (one dataset, splits as a sidecar or the format's own) | separate (OUT/train, OUT/val, OUT/test).",
    ),
    video: bool = typer.Option(
        False, "--video/--no-video", help="LeRobot: cameras as MP4 video (PyAV) instead of PNG images."
    ),
    codec: str = typer.Option(
        "libsvtav1",
        "--codec",
        metavar="libsvtav1|h264",
        help="With --video: libsvtav1 (AV1, lerobot's default) or h264.",
    ),
    chunk: int = typer.Option(16, "--chunk", help="Action chunk length (Diffusion Policy horizon, the loader)."),
    history: int = typer.Option(2, "--history", help="Observation history length (n_obs_steps)."),
    verify: bool = typer.Option(
        False,
        "--verify",
        help="After writing, load the export with its real consumer "
        "and compare every value with the source; refused (exit 2) naming the extra "
        "to install when the consumer is not installed.",
    ),
    strict: bool = typer.Option(
        False,
        "--strict",
        help="Refuse the whole export when an episode is off the "
        "control clock (default: leave it out, reported with its T code).",
    ),
    max_refused: float = typer.Option(
        0.10,
        "--max-refused",
        help="Fail (exit 2) when more than this share of the episodes is off the control clock (docs/export.md).",
    ),
    card_only: bool = typer.Option(
        False,
        "--card-only",
        help="OUT is an existing export of INPUT: write its "
        "README.md (the card), load_dataset.py and visualize_episodes.ipynb again, "
        "nothing else.",
    ),
    fps: Optional[float] = typer.Option(
        None,
        "--fps",
        help="Export at this rate: control_hz divided by a whole number k keeps every k-th frame (docs/export.md).",
    ),
    image_size: Optional[str] = typer.Option(
        None,
        "--image-size",
        metavar="HxW",
        help="Resize every exported camera to H by W pixels (area average; docs/export.md).",
    ),
    image_fit: str = typer.Option(
        "pad",
        "--image-fit",
        help="With --image-size: pad (aspect kept, black borders) | crop (aspect kept, centre cut) | stretch.",
    ),
    given=None,  # the input and run options, given by stage_options
    report=None,  # given by stage_options
) -> None:
    """Write a training format (LeRobot v3.0, RLDS, robomimic, ACT, Diffusion Policy) with splits, train
    statistics, an episode map and a dataset card."""
    from democli.pipeline.export import export as run_export

    result = run_export(
        input,
        to=to,
        out=out,
        split_layout=split_layout,
        video=video,
        codec=codec,
        chunk=chunk,
        history=history,
        verify=verify,
        strict=strict,
        max_refused=max_refused,
        card_only=card_only,
        fps=fps,
        image_size=image_size,
        image_fit=image_fit,
        **given,
    )
    if card_only:
        common.finish(result, report, f"wrote the card, load_dataset.py and visualize_episodes.ipynb of {result.out}")
        return
    common.finish(
        result, report, f"wrote {result.out} ({result.format}: {result.episodes} episodes, {result.frames} frames)"
    )
    if result.verify is not None:
        v = result.verify
        typer.echo(
            f"verify: {v['status']}: {v.get('message') or v['consumer']}"
            + (f" ({v.get('episodes')} episodes, {v.get('frames')} frames equal)" if v["status"] == "ok" else ""),
            err=True,
        )
        if v["status"] == "mismatch":
            raise typer.Exit(1)
