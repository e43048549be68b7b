"""Re-check a version folder against its manifest: bit rot, tampering, partial copies.

The manifest itself is checked first against its own ``digest`` (an edited ``frames`` count is
reported as ``changed dataset.json``). An export folder (no dataset.json) is re-hashed against
its ``checksums.json``. Every one-episode file is re-hashed against its episode's content hash, and every sidecar's
sha256 recomputed — multi-episode source files and the reader metadata carried beside them
under sources/ are sidecars too — and files the manifest does not list are reported as extra.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from democli.errors import InputError, read_json
from democli.version import (
    EXPORT_CHECKSUMS,
    MANIFEST,
    file_hash,
    folder_checksums,
    manifest_digest,
    read_manifest,
    safe_relpath,
    sha256_file,
)


@dataclass
class VerifyResult:
    version: Path
    checked: int = 0
    missing: list[str] = field(default_factory=list)
    changed: list[str] = field(default_factory=list)
    extra: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.changed or self.extra)

    def to_dict(self) -> dict:
        return {
            "version": str(self.version),
            "checked": self.checked,
            "missing": self.missing,
            "changed": self.changed,
            "extra": self.extra,
            "ok": self.ok,
        }


def verify_export(root: Path) -> VerifyResult:
    """An export folder re-hashed against its checksums.json (written when it was committed)."""
    doc = read_json(root / EXPORT_CHECKSUMS, hint="re-export it; the checksums are written with the export")
    listed = doc.get("files") if isinstance(doc, dict) else None
    if not isinstance(listed, dict) or not all(isinstance(v, str) for v in listed.values()):
        raise InputError(f"{root / EXPORT_CHECKSUMS}: malformed (files must map paths to hashes)")
    result = VerifyResult(root)
    found = folder_checksums(root)["files"]
    for rel, digest in sorted(listed.items()):
        safe_relpath(rel)
        result.checked += 1
        if rel not in found:
            result.missing.append(rel)
        elif found[rel] != digest:
            result.changed.append(rel)
    result.extra = sorted(set(found) - set(listed))
    return result


def verify(version_dir: Path) -> VerifyResult:
    root = Path(version_dir)
    if not (root / MANIFEST).is_file() and (root / EXPORT_CHECKSUMS).is_file():
        return verify_export(root)
    manifest = read_manifest(root)
    result = VerifyResult(root)
    listed = {MANIFEST}
    result.checked += 1
    if manifest.get("digest") is not None and manifest["digest"] != manifest_digest(manifest):
        result.changed.append(MANIFEST)  # edited by hand: its frames, hashes or ids are not what was written
    for rel, digest in sorted(manifest["sidecars"].items()):
        rel = safe_relpath(rel)
        listed.add(rel)
        result.checked += 1
        path = root / rel
        if not path.is_file():
            result.missing.append(rel)
        elif sha256_file(path) != digest:
            result.changed.append(rel)
    for entry in manifest["episodes"]:
        rel = safe_relpath(entry["source"]["path"])
        result.checked += 1
        path = root / rel
        if rel in listed:  # several episodes of one source: hashed once
            continue
        listed.add(rel)
        if not path.is_file():
            result.missing.append(rel)
        elif entry["source"].get("locator") is None and file_hash(path) != entry["hash"]:
            result.changed.append(rel)
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in sorted(filenames):
            rel = (Path(dirpath) / name).relative_to(root).as_posix()
            if rel not in listed:
                result.extra.append(rel)
    return result
