"""democli show"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from democli.cli import common
from democli.cli.app import app


@app.command()
def show(
    version: Path = typer.Argument(..., help="A version folder."),
    episode: Optional[str] = typer.Argument(None, help="The episode id (as in dataset.json; --list prints them)."),
    list_: bool = typer.Option(
        False,
        "--list",
        help="List the version's episodes (id, frames, duration, task, "
        "operator, success, split) instead of drawing one.",
    ),
    out: Optional[Path] = typer.Option(
        None, "-o", "--out", help="EPISODE.png (default: a contact sheet) or EPISODE.mp4 (a playback)."
    ),
    every: int = typer.Option(
        1, "--every", help="In an .mp4, draw every Nth frame (played at the control rate divided by N)."
    ),
    contract: Optional[Path] = common.CONTRACT,
    force: bool = common.FORCE,
    new_contract: bool = common.NEW_CONTRACT,
) -> None:
    """Look at one episode: camera frames over time, the end-effector path in 3-D with findings at their
    frames, every action dimension over time; an .mp4 plays it back with the plots advancing."""
    if list_ or episode is None:
        from democli.errors import UsageError
        from democli.summary import episode_rows, format_rows

        if episode is not None:
            raise UsageError("--list lists every episode; give it no EPISODE")
        if not list_:
            raise UsageError("which episode? give its id", hint=f"democli show {version} --list lists them")
        _require_version(version)
        typer.echo(format_rows(episode_rows(version)), nl=False)
        return
    from democli.pipeline.show import show as run_show

    result = run_show(version, episode, out=out, contract=contract, new_contract=new_contract, force=force, every=every)
    extra = f", {result.video_frames} video frames" if result.video_frames is not None else ""
    typer.echo(f"wrote {result.out} ({result.episode}: {result.frames} frames{extra})", err=True)


def _require_version(version: Path) -> None:
    from democli.errors import UsageError
    from democli.version import MANIFEST

    if not (Path(version) / MANIFEST).is_file():
        raise UsageError(
            f"{version} is not a version folder (it has no dataset.json)",
            hint=f"make one first: democli validate {version} -o VERSION",
        )
