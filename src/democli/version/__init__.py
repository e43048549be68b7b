"""The dataset version folder (DESIGN §2): manifest, hashes, links, locks, atomic rename.

Everything that writes a version goes through VersionWriter, so a version at OUT is either
absent or complete, whatever happens to the process that writes it. One module per concern:

- ``manifest``: dataset.json — built, digested, read back and checked (shape, safe paths).
- ``links``: the files of a version — content hashes, episode files brought in (reflink, hard
  link or reference), an export's checksums, sidecars read back.
- ``lock``: ``OutputLock``, the lock beside OUT that keeps a second writer out.
- ``writer``: the atomic outputs — ``AtomicFolder``, ``VersionWriter``, ``atomic_file``, the
  scratch folders of stages that rewrite episodes, and the cleaning of dead writers' leftovers.
- ``files``: one file written durably (fsync, atomic replace) and an OSError's WriteError.
- ``crash``: the test hooks ``DEMOCLI_KILL_AT`` / ``DEMOCLI_STOP_AT`` (``crash_point``).

Import from ``democli.version``; the names below are its interface.
"""

from __future__ import annotations

from democli.version.crash import KILL_ENV, STOP_ENV, crash_point
from democli.version.files import Data, PathLike, tmp_write, write_error
from democli.version.links import (
    EXPORT_CHECKSUMS,
    SIDECAR_LIMIT,
    bring_in,
    file_hash,
    folder_checksums,
    has_sidecar,
    read_sidecar,
    sha256_file,
)
from democli.version.lock import OutputLock
from democli.version.manifest import (
    FORMAT_VERSION,
    MANIFEST,
    MANIFEST_LIMIT,
    build_manifest,
    canonical_json,
    canonical_json_chunks,
    is_version,
    manifest_digest,
    read_manifest,
    safe_id,
    safe_relpath,
)
from democli.version.writer import (
    SCRATCH_KINDS,
    AtomicFolder,
    VersionWriter,
    atomic_file,
    clean_leftovers,
    scratch_folder,
    write_file_atomically,
)

__all__ = [
    "EXPORT_CHECKSUMS",
    "FORMAT_VERSION",
    "KILL_ENV",
    "MANIFEST",
    "MANIFEST_LIMIT",
    "SCRATCH_KINDS",
    "SIDECAR_LIMIT",
    "STOP_ENV",
    "AtomicFolder",
    "Data",
    "OutputLock",
    "PathLike",
    "VersionWriter",
    "atomic_file",
    "bring_in",
    "build_manifest",
    "canonical_json",
    "canonical_json_chunks",
    "clean_leftovers",
    "crash_point",
    "file_hash",
    "folder_checksums",
    "has_sidecar",
    "is_version",
    "manifest_digest",
    "read_manifest",
    "read_sidecar",
    "safe_id",
    "safe_relpath",
    "scratch_folder",
    "sha256_file",
    "tmp_write",
    "write_error",
    "write_file_atomically",
]
