"""F206: RLDS shardLengths declare more records than the shard holds."""

from reader_samples import rlds_folder

from democli.pipeline import RunOptions
from democli.pipeline.validate import validate

from conftest import CONTRACT


def run(tmp_path):
    folder, _ = rlds_folder(tmp_path, {"train": 3}, declared={"train": 4})
    report = validate(
        folder.parent.parent, contract=CONTRACT, select=("F206",), run=RunOptions(workers=1, cache_dir=None)
    ).report
    return report, [{"code": "F206", "key": "toy-train.tfrecord-00000-of-00001", "frames": None, "episode": None}]
