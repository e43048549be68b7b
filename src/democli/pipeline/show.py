"""show: one episode of a version as a picture (``.png``) or a playback (``.mp4``), with its
findings marked (docs/report.md). The drawing is ``visual.show``'s."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from democli.checks.view import EpisodeView
from democli.errors import OutputExistsError, UsageError
from democli.formats import open_episode, open_input
from democli.pipeline import check_output, resolve_contract
from democli.version import atomic_file
from democli.visual.document import lineage_section


@dataclass
class ShowResult:
    out: Path
    episode: str
    frames: int
    video_frames: int | None = None
    marked: list[tuple[str, str, int, int]] = field(default_factory=list)  # camera timeline: code, key, frames


def show(
    version: Path,
    episode: str,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    new_contract: bool = False,
    force: bool = False,
    every: int = 1,
) -> ShowResult:
    """One episode as a picture (``.png``) or a playback (``.mp4``), with its findings marked."""
    from democli.visual import show as render

    version = Path(version)
    inp = open_input(version)
    if inp.manifest is None:
        raise UsageError(
            f"show needs a version folder; {version} has no dataset.json",
            hint=f"make one first: democli validate {version} -o VERSION",
        )
    refs = {ref.id: ref for ref in inp.refs}
    if episode not in refs:
        from democli.summary import nearest_ids

        close = nearest_ids(episode, sorted(refs))
        raise UsageError(
            f"{version} has no episode {episode!r}" + (f"; nearest: {', '.join(close)}" if close else ""),
            hint=f"democli show {version} --list lists its episodes; democli diff OLDER {version} "
            "says which stage removed one and why",
        )
    out = Path(out) if out is not None else Path(f"{episode}.png")
    check_output(version, out)
    suffix = out.suffix.lower()
    if suffix not in (".png", ".mp4"):
        raise UsageError(f"-o {out}: the file must end in .png (a picture) or .mp4 (a playback)")
    if every < 1:
        raise UsageError(f"--every must be 1 or more, got {every}")
    if out.exists() and not force:
        raise OutputExistsError(f"{out} already exists", hint="pass --force to replace it")
    resolved = resolve_contract(inp, contract, new_contract)
    _rows, reports, _ = lineage_section(version)
    unique: dict[tuple[Any, ...], dict[str, Any]] = {}
    for entry in reports:
        for f in entry["report"].get("findings", []):
            if f.get("episode") == episode:
                unique.setdefault((f["code"], f.get("key"), tuple(f["frames"] or ()), f["message"]), f)
    findings = sorted(unique.values(), key=lambda f: ((f["frames"] or [-1])[0], f["code"]))
    # the episode stays open while drawing: cameras are read when drawn, never whole
    with open_episode(inp.root, refs[episode], resolved.contract) as ep, atomic_file(out, force=force) as tmp:
        view = EpisodeView(ep, resolved.contract)
        data = render.load(view)
        data["camera_findings"] = render.camera_findings(view, findings)
        marked = [(f["code"], f["key"], int(f["frames"][0]), int(f["frames"][1])) for f in data["camera_findings"]]
        if suffix == ".png":
            render.contact_sheet(data, findings, tmp)
            result = ShowResult(out, episode, data["frames"], marked=marked)
        else:
            n = render.playback(data, findings, tmp, every=every)
            result = ShowResult(out, episode, data["frames"], n, marked)
    return result
