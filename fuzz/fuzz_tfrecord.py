"""Fuzz TFRecord framing, the tf.train.Example decoder and the RLDS reader with one shard.

python fuzz/fuzz_tfrecord.py CORPUS_DIR [libFuzzer flags]   (seeds: corpus.py OUT/tfrecord)
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import common  # noqa: E402

with common.instrumented():
    from democli.formats.protobuf import parse_example
    from democli.formats.tfrecord import RecordError, iter_records

_state = {}


def one_input(data: bytes) -> None:
    if not _state:
        folder = common.workdir("rlds")
        shard = sorted(folder.rglob("*.tfrecord-*"))[0]
        _state.update(folder=folder, shard=shard, contract=common.contract(), tree=common.pristine_of(folder))
    if data.startswith(common.PLANT_MARK):  # links out, FIFOs, folders in the RLDS folder
        common.plant_program(_state["folder"], _state["tree"], data)
        common.check_folder(_state["folder"], _state["contract"])
        common.plant_program(_state["folder"], _state["tree"], common.PLANT_MARK)  # restored
        return
    _state["shard"].write_bytes(data)
    try:  # the framing and decoder raise ValueErrors with a message; the readers turn them into F207
        for _index, payload in iter_records(_state["shard"]):
            if not isinstance(payload, RecordError):
                parse_example(payload)
    except ValueError:
        pass
    common.check_folder(_state["folder"], _state["contract"])


if __name__ == "__main__":
    common.main(one_input)
