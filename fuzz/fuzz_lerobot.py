"""Fuzz the LeRobot v3.0 reader: an input starting with '{' replaces meta/info.json, one starting
with common.PLANT_MARK plants links out, FIFOs, folders and device links in the folder
(common.plant_program), any other replaces the data parquet file.

python fuzz/fuzz_lerobot.py CORPUS_DIR [libFuzzer flags]   (seeds: corpus.py OUT/lerobot)
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import common  # noqa: E402

with common.instrumented():
    import democli.formats  # noqa: F401
    import democli.formats.lerobot  # noqa: F401

_state = {}


def one_input(data: bytes) -> None:
    if not _state:
        folder = common.workdir("lerobot")
        _state.update(
            folder=folder,
            contract=common.contract(),
            info=folder / "meta" / "info.json",
            data=sorted((folder / "data").rglob("*.parquet"))[0],
        )
        _state["pristine"] = {p: p.read_bytes() for p in (_state["info"], _state["data"])}
        _state["tree"] = common.pristine_of(folder)
    if data.startswith(common.PLANT_MARK):
        common.plant_program(_state["folder"], _state["tree"], data)
        common.check_folder(_state["folder"], _state["contract"])
        common.plant_program(_state["folder"], _state["tree"], common.PLANT_MARK)  # restored
        return
    for path, content in _state["pristine"].items():  # the other file stays valid
        path.write_bytes(content)
    (_state["info"] if data[:1] == b"{" else _state["data"]).write_bytes(data)
    common.check_folder(_state["folder"], _state["contract"])


if __name__ == "__main__":
    common.main(one_input)
