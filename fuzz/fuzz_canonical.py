"""Fuzz the canonical HDF5 episode reader and the per-episode rules with one episode file.

python fuzz/fuzz_canonical.py CORPUS_DIR [libFuzzer flags]   (seeds: corpus.py OUT/canonical)
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import common  # noqa: E402

with common.instrumented():
    import democli.formats  # noqa: F401
    import democli.stages.validate  # noqa: F401

_state = {}


def one_input(data: bytes) -> None:
    if not _state:
        folder = Path(common.workdir("version")).parent / "raw"
        folder.mkdir()
        _state.update(folder=folder, contract=common.contract())
    (_state["folder"] / "episode_000000.h5").write_bytes(data)
    common.check_folder(_state["folder"], _state["contract"])


if __name__ == "__main__":
    common.main(one_input)
