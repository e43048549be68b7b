"""Fuzz the contract loader (YAML with its safety limits, then the schema) with one file's bytes.

python fuzz/fuzz_contract.py CORPUS_DIR [libFuzzer flags]   (seeds: corpus.py OUT/contract)
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import common  # noqa: E402

with common.instrumented():
    from democli.contract import load_contract

_state = {}


def one_input(data: bytes) -> None:
    if not _state:
        _state["path"] = common.scratch("contract") / "contract.yaml"
    _state["path"].write_bytes(data)
    load_contract(_state["path"])


if __name__ == "__main__":
    common.main(one_input)
