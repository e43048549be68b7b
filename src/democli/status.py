"""``democli status BUILD``: for each version folder of a build, up to date or stale and why,
from the manifests (and the Makefile's stamps) alone; no episode is read.

A version is stale when its input (the parent version) was rewritten since it was made, the
contract it was checked against differs from its parent's, the democli that made it is not
this one, or the Makefile's stamp for it (``BUILD/.stamps/<folder>``: the options, and for the
first stage the data, that ``make dataset`` would use now) is newer than it. A version made
from a stale one is stale too: make would redo it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from democli import __version__
from democli.errors import DemocliError, UsageError
from democli.version import MANIFEST, read_manifest, sha256_file

STAMPS = ".stamps"


@dataclass(frozen=True)
class StageStatus:
    folder: str  # as the user would type it: BUILD/NAME
    stage: str
    reasons: tuple[str, ...] = ()

    @property
    def stale(self) -> bool:
        return bool(self.reasons)


@dataclass
class BuildStatus:
    build: Path
    stages: list[StageStatus] = field(default_factory=list)

    @property
    def stale(self) -> list[StageStatus]:
        return [s for s in self.stages if s.stale]


def _stamp(build: Path, name: str) -> Path:
    stamps = build / STAMPS
    direct = stamps / name
    if direct.is_file() or not name.startswith("07-export-"):
        return direct
    return stamps / "07-export"  # every export shares one stamp


def status(build: Path) -> BuildStatus:
    """Each version folder under ``build`` (in name order, the order make runs them) with the
    reasons it is stale; an empty list of reasons is up to date."""
    build = Path(build)
    if not build.is_dir():
        raise UsageError(f"{build}: no such build folder", hint="make dataset writes one; democli status BUILD")
    result = BuildStatus(build)
    stale_paths: set[Path] = set()
    for folder in sorted(p for p in build.iterdir() if p.is_dir() and (p / MANIFEST).is_file()):
        try:
            m = read_manifest(folder)
        except DemocliError as exc:
            result.stages.append(StageStatus(f"{build.as_posix()}/{folder.name}", "?", (f"unreadable: {exc}",)))
            stale_paths.add(folder.resolve())
            continue
        reasons: list[str] = []
        parent = m.get("parent")
        if isinstance(parent, dict) and isinstance(parent.get("path"), str):
            ppath = Path(os.path.normpath(folder / parent["path"]))
            shown = os.path.relpath(ppath, build.parent) if not build.is_absolute() else str(ppath)
            shown = Path(shown).as_posix()
            if not (ppath / MANIFEST).is_file():
                reasons.append(f"input missing: {shown} is gone")
            else:
                if sha256_file(ppath / MANIFEST) != parent.get("sha256"):
                    reasons.append(f"input changed: {shown} was rewritten after this version was made")
                try:
                    pc = read_manifest(ppath)["contract"]
                except (DemocliError, KeyError):
                    pc = None
                mc = m.get("contract") or {}
                if pc is not None and pc.get("sha256") != mc.get("sha256"):
                    reasons.append(
                        f"contract changed: {shown} has {pc.get('name')} {pc.get('version')} "
                        f"({str(pc.get('sha256'))[:12]}), this version {mc.get('name')} "
                        f"{mc.get('version')} ({str(mc.get('sha256'))[:12]})"
                    )
                if ppath.resolve() in stale_paths and not reasons:
                    reasons.append(f"input stale: {shown} will be redone first")
        made_by = (m.get("stage") or {}).get("democli")
        if made_by != __version__:
            reasons.append(f"democli version changed: made by democli {made_by}, this is {__version__}")
        stamp = _stamp(build, folder.name)
        if stamp.is_file() and stamp.stat().st_mtime > (folder / MANIFEST).stat().st_mtime:
            text = " ".join(stamp.read_text(encoding="utf-8").split())
            reasons.append(f"options changed: make would run it with [{text}] ({STAMPS}/{stamp.name})")
        if reasons:
            stale_paths.add(folder.resolve())
        result.stages.append(
            StageStatus(f"{build.as_posix()}/{folder.name}", (m.get("stage") or {}).get("command", "?"), tuple(reasons))
        )
    return result


def format_status(s: BuildStatus) -> str:
    """One line per version (dvc status's shape), each reason indented below, then a summary."""
    if not s.stages:
        return f"{s.build.as_posix()}: no version folders yet; make dataset would build every stage\n"
    width = max(len(st.folder) for st in s.stages)
    lines = []
    for st in s.stages:
        lines.append(f"{st.folder:<{width}}  {st.stage:<10} {'stale' if st.stale else 'up to date'}".rstrip())
        lines += [f"    {r}" for r in st.reasons]
    stale = s.stale
    if stale:
        lines.append(
            f"{len(stale)} of {len(s.stages)} versions stale; make dataset would redo them, from {stale[0].folder}"
        )
    else:
        lines.append(f"all {len(s.stages)} versions up to date")
    return "\n".join(lines) + "\n"
