"""Fuzz a version's dataset.json: read_manifest, opening the version, and verify.

python fuzz/fuzz_manifest.py CORPUS_DIR [libFuzzer flags]   (seeds: corpus.py OUT/manifest)
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import common  # noqa: E402

with common.instrumented():
    from democli.formats import open_input
    from democli.verify import verify
    from democli.version import read_manifest

_state = {}


def one_input(data: bytes) -> None:
    if not _state:
        _state["version"] = common.workdir("version")
    (_state["version"] / "dataset.json").write_bytes(data)
    read_manifest(_state["version"])
    open_input(_state["version"])
    verify(_state["version"])


if __name__ == "__main__":
    common.main(one_input)
