"""Episode files of a raw folder that are symbolic links leading outside it (F108).

``open_input`` leaves such a file out of the run unless ``--follow-symlinks``; a stage that
reads a raw folder reports each one, so a link is never dropped without a word. (A version's
links are refused later, in ``pipeline.run_map``, as the stage's read failure.)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from democli.formats import Input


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
