"""What the source says about itself beyond its arrays, for an export to carry where the target
format can hold it: the robot type and rate a LeRobot ``meta/info.json`` or an RLDS
``metadata.json`` declares, the cameras the source declares, and a robomimic file's
``/data`` attributes (``env_args`` and the rest). Read from the files the episodes point at
(a version's ``sources/``, or the raw input itself), never from anything outside IN.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class SourceFacts:
    formats: tuple[str, ...] = ()
    robot_type: str | None = None
    fps: float | None = None
    cameras: tuple[str, ...] = ()  # declared camera features, source names
    robomimic_attrs: dict[str, Any] = field(default_factory=dict)  # /data attributes but total
    robomimic_files: tuple[str, ...] = ()


def _json(path: Path) -> dict:
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def _lerobot_info(root: Path, rel: str) -> dict:
    here = (root / rel).parent
    for folder in (here, *here.parents):
        if (folder / "meta" / "info.json").is_file():
            return _json(folder / "meta" / "info.json")
        if folder == root or len(folder.parts) <= len(root.parts):
            break
    return {}


def source_facts(root: Path, refs) -> SourceFacts:
    facts = SourceFacts()
    formats: list[str] = []
    seen: set[tuple[str, str]] = set()
    files: list[str] = []
    for ref in refs:
        fmt = getattr(ref, "format", None) or ""
        if fmt not in formats:
            formats.append(fmt)
        if (fmt, ref.path) in seen:
            continue
        seen.add((fmt, ref.path))
        if fmt == "lerobot" and facts.robot_type is None:
            info = _lerobot_info(Path(root), ref.path)
            rt = info.get("robot_type")
            if isinstance(rt, str) and rt and rt.lower() not in ("unknown", "none", "null"):
                facts.robot_type = rt
            if isinstance(info.get("fps"), (int, float)) and not isinstance(info.get("fps"), bool):
                facts.fps = float(info["fps"])
            feats = info.get("features") or {}
            facts.cameras = tuple(
                sorted(k for k, v in feats.items() if isinstance(v, dict) and v.get("dtype") in ("video", "image"))
            )
        elif fmt == "rlds" and facts.fps is None:
            meta = _json((Path(root) / ref.path).parent / "metadata.json")
            hz = meta.get("control_hz")
            if isinstance(hz, (int, float)) and not isinstance(hz, bool) and hz > 0:
                facts.fps = float(hz)
            rt = meta.get("robot_type")
            if isinstance(rt, str) and rt and facts.robot_type is None:
                facts.robot_type = rt
        elif fmt == "robomimic":
            files.append(ref.path)
            if not facts.robomimic_attrs:
                facts.robomimic_attrs = _robomimic_attrs(Path(root) / ref.path if ref.path else Path(root))
    facts.formats = tuple(formats)
    facts.robomimic_files = tuple(files)
    return facts


def _robomimic_attrs(path: Path) -> dict[str, Any]:
    import h5py

    from democli.formats.grouped import plain

    try:
        with h5py.File(path, "r") as f:
            return {k: plain(v) for k, v in f["data"].attrs.items() if k != "total"}
    except (OSError, KeyError):
        return {}
