"""The user's result cache: a batch already seen is not read again.

Two tables, both small JSON files under the cache folder: file identity (real path, size,
mtime, inode, ctime) → content hash, so unchanged files are not even hashed again; and
(content hash, contract hash, democli version, options) → the episode's results. A
damaged entry is ignored and rewritten, never trusted.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

LAYOUT = "v1"


def default_cache_dir() -> Path:
    if os.environ.get("DEMOCLI_CACHE_DIR"):
        return Path(os.environ["DEMOCLI_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "democli"


def _key(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


class ResultCache:
    def __init__(self, root: Path | None):
        self.root = Path(root) / LAYOUT if root is not None else None

    @property
    def enabled(self) -> bool:
        return self.root is not None

    def _path(self, table: str, key: str) -> Path:
        assert self.root is not None
        return self.root / table / key[:2] / f"{key}.json"

    def _get(self, table: str, key: str) -> Any:
        if self.root is None:
            return None
        try:
            with open(self._path(table, key), encoding="utf-8") as fh:
                return json.load(fh)
        except (OSError, ValueError):
            return None

    def _put(self, table: str, key: str, value: Any) -> None:
        if self.root is None:
            return
        path = self._path(table, key)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "w", encoding="utf-8") as fh:
                json.dump(value, fh, sort_keys=True)
            os.replace(tmp, path)
        except OSError:
            # A read-only or full cache folder must never fail a run; it only costs speed.
            try:
                tmp.unlink()
            except OSError:
                pass

    def file_hash(self, path: Path, compute) -> str:
        st = os.stat(path)
        key = _key(os.path.realpath(path), st.st_size, st.st_mtime_ns, st.st_ino, st.st_dev, st.st_ctime_ns)
        hit = self._get("files", key)
        if isinstance(hit, str):
            return hit
        value = compute(path)
        self._put("files", key, value)
        return value

    def result_key(self, *parts: Any) -> str:
        return _key(*parts)

    def get_result(self, key: str) -> dict | None:
        hit = self._get("results", key)
        return hit if isinstance(hit, dict) else None

    def put_result(self, key: str, value: dict) -> None:
        self._put("results", key, value)
