"""The manifest, dataset.json (DESIGN §2): building it, its canonical JSON and digest, and reading
one back checked for shape and safe paths."""

from __future__ import annotations

import hashlib
import itertools
import json
from pathlib import Path
from typing import Any, Iterator

from democli.errors import InputError
from democli.version.files import PathLike

FORMAT_VERSION = 1
MANIFEST = "dataset.json"


def canonical_json(obj: Any) -> bytes:
    return b"".join(canonical_json_chunks(obj))


def canonical_json_chunks(obj: Any, size: int = 1 << 16) -> Iterator[bytes]:
    """canonical_json's bytes in pieces of about ``size``: an indented dump is encoded in pure
    Python, one small string per token, and joining those for a manifest of 5,000 episodes
    costs several megabytes at once."""
    encoder = json.JSONEncoder(sort_keys=True, indent=2, ensure_ascii=False, allow_nan=False)
    pending, length = [], 0
    for piece in itertools.chain(encoder.iterencode(obj), ("\n",)):
        pending.append(piece)
        length += len(piece)
        if length >= size:
            yield "".join(pending).encode("utf-8")
            pending, length = [], 0
    if pending:
        yield "".join(pending).encode("utf-8")


def safe_relpath(s: str) -> str:
    # One spelling per file: "." components are refused too, so a path compares equal to itself.
    if not isinstance(s, str) or not s:
        raise InputError(f"invalid path in manifest: {s!r}")
    if "\x00" in s or "\\" in s or s.startswith("/"):
        raise InputError(f"unsafe path {s!r}: must be a relative POSIX path")
    if any(part in ("", ".", "..") for part in s.split("/")):
        raise InputError(f"unsafe path {s!r}: empty, '.' or '..' component")
    return s


def safe_id(s: Any) -> str:
    """s itself when it is an episode id safe as one file name (DESIGN §3): non-empty text of at
    most 255 bytes with no '/', '\\' or NUL, not '.' or '..'. Checked on every id read from a
    manifest before anything builds a path from it (clean writes ``episodes/ID.h5``)."""
    from democli.safepath import UnsafePath, check_component

    try:
        return check_component(s, what="episode id")
    except UnsafePath as e:
        raise InputError(f"unsafe {e.message}") from None


def _check_parent_path(s: Any) -> None:
    # The parent lives beside this version, so "../v3" is legitimate; only absolute paths
    # (which would tie the manifest to one machine) and unparsable ones are refused.
    if not isinstance(s, str) or not s or s.startswith("/") or "\x00" in s or "\\" in s:
        raise InputError(f"invalid parent path in manifest: {s!r}")


_ENTRY_KEYS = {"id", "source", "hash", "frames", "bytes"}
_SOURCE_KEYS = {"path", "locator"}


def build_manifest(
    *,
    name: str,
    contract: dict[str, Any],
    parent: dict[str, str] | None,
    stage: dict[str, Any],
    sidecars: dict[str, str],
    episodes: list[dict[str, Any]],
) -> dict[str, Any]:
    eps, seen = [], set()
    for ep in episodes:
        if ep["id"] in seen:
            raise InputError(
                f"two episodes with id {ep['id']!r}", hint="episode ids must be unique within a version (DESIGN §3)"
            )
        seen.add(ep["id"])
        safe_id(ep["id"])
        src = ep["source"]
        safe_relpath(src["path"])
        # An entry already in the manifest's shape is kept, not copied: at 5,000 episodes each
        # copy is another megabyte or two of the driver's peak.
        if ep.keys() == _ENTRY_KEYS and src.keys() == _SOURCE_KEYS:
            eps.append(ep)
        else:
            eps.append(
                {
                    "id": ep["id"],
                    "source": {"path": src["path"], "locator": src.get("locator")},
                    "hash": ep["hash"],
                    "frames": ep["frames"],
                    "bytes": ep["bytes"],
                }
            )
    eps.sort(key=lambda e: e["id"])
    if parent is not None:
        _check_parent_path(parent["path"])
        parent = {"path": parent["path"], "sha256": parent["sha256"]}
    return {
        "format": FORMAT_VERSION,
        "name": name,
        "contract": {k: contract[k] for k in ("name", "version", "sha256")},
        "parent": parent,
        "stage": {k: stage[k] for k in ("command", "options", "democli")},
        "sidecars": {safe_relpath(k): v for k, v in sorted(sidecars.items())},
        "episodes": eps,
    }


def manifest_digest(manifest: dict[str, Any]) -> str:
    """The manifest's own checksum, over its canonical JSON without the ``digest`` field: verify
    recomputes it, so an edited ``frames`` count or hash in dataset.json is reported, not trusted."""
    body = {k: v for k, v in manifest.items() if k != "digest"}
    return "sha256:" + hashlib.sha256(canonical_json(body)).hexdigest()


def is_version(path: PathLike) -> bool:
    return Path(path).is_dir() and (Path(path) / MANIFEST).is_file()


MANIFEST_LIMIT = 1 << 30  # a million episodes' entries fit; /dev/zero does not


def read_manifest(version_dir: Path) -> dict[str, Any]:
    """The version's dataset.json, read only as the regular file it is (a FIFO, a device or a link
    out of the folder is refused: safepath.read_regular), checked for shape and safe paths."""
    from democli.safepath import read_regular

    path = Path(version_dir) / MANIFEST
    try:
        m = json.loads(read_regular(path, MANIFEST_LIMIT, what="democli manifest").decode("utf-8"))
    except FileNotFoundError:
        raise InputError(
            f"{path} not found: {version_dir} is not a democli version folder",
            hint="make one with: democli validate RAW -o OUT",
        ) from None
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT_VERSION:
        found = m.get("format") if isinstance(m, dict) else None
        raise InputError(
            f"{path}: format {found!r} is not supported (expected {FORMAT_VERSION})",
            hint="this version was written by another democli release",
        )
    try:
        _check_shape(m)
        for ep in m["episodes"]:
            safe_id(ep["id"])
            safe_relpath(ep["source"]["path"])
        for rel in m["sidecars"]:
            safe_relpath(rel)
        if m["parent"] is not None:
            _check_parent_path(m["parent"]["path"])
    except InputError as e:
        raise InputError(f"{path}: {e.message}") from None
    except (KeyError, TypeError) as e:
        raise InputError(f"{path}: malformed manifest ({e!r})") from None
    return m


def _check_shape(m: dict[str, Any]) -> None:
    """Every field a reader of the manifest indexes, with its type: whatever opens a version after
    read_manifest may then trust it (a hand-edited or damaged dataset.json is refused here)."""

    def need(ok: bool, where: str, what: str) -> None:
        if not ok:
            raise InputError(f"malformed manifest: {where} must be {what}")

    def is_int(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0

    need(isinstance(m.get("name"), str), "name", "a string")
    need(m.get("digest") is None or isinstance(m["digest"], str), "digest", "a string")
    need(isinstance(m.get("episodes"), list), "episodes", "a list")
    need(isinstance(m.get("sidecars"), dict), "sidecars", "an object")
    need(isinstance(m.get("stage"), dict), "stage", "an object")
    need(isinstance(m.get("contract"), dict), "contract", "an object")
    need("parent" in m and (m["parent"] is None or isinstance(m["parent"], dict)), "parent", "null or an object")
    if m["parent"] is not None:
        need(isinstance(m["parent"].get("sha256"), str), "parent.sha256", "a string")
    for rel, digest in m["sidecars"].items():
        need(isinstance(digest, str), f"sidecars[{rel!r}]", "a sha256 string")
    for i, ep in enumerate(m["episodes"]):
        where = f"episodes[{i}]"
        need(isinstance(ep, dict), where, "an object")
        need(isinstance(ep.get("id"), str) and ep["id"] != "", f"{where}.id", "a non-empty string")
        need(ep.get("hash") is None or isinstance(ep["hash"], str), f"{where}.hash", "a string or null")
        need("hash" in ep, f"{where}.hash", "present")
        need(is_int(ep.get("frames")), f"{where}.frames", "a whole number")
        need(is_int(ep.get("bytes")), f"{where}.bytes", "a whole number")
        src = ep.get("source")
        need(isinstance(src, dict) and isinstance(src.get("path"), str), f"{where}.source.path", "a string")
        need(
            src.get("locator") is None or isinstance(src["locator"], str), f"{where}.source.locator", "a string or null"
        )
