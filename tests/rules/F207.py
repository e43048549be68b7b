"""F207: one TFRecord payload byte changed after writing; its CRC32C no longer matches."""

from reader_samples import rlds_folder

from democli.formats.tfrecord import scan
from democli.pipeline import RunOptions
from democli.pipeline.validate import validate

from conftest import CONTRACT


def run(tmp_path):
    folder, _ = rlds_folder(tmp_path, {"train": 3})
    shard = folder / "toy-train.tfrecord-00000-of-00001"
    record = scan(shard)[0][1]
    data = bytearray(shard.read_bytes())
    data[record.offset + record.length // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    report = validate(folder, contract=CONTRACT, select=("F207",), run=RunOptions(workers=1, cache_dir=None)).report
    return report, [{"code": "F207", "key": None, "frames": None, "episode": "train_000001"}]
