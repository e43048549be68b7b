"""F202: a declared split range naming absent episodes (the real v3.0 sample, repaired, then damaged)."""

from reader_samples import edit_info, lerobot_clean

from democli.pipeline import RunOptions
from democli.pipeline.validate import validate

from conftest import CONTRACT


def run(tmp_path):
    folder = lerobot_clean(tmp_path)
    edit_info(folder, lambda info: info.update(splits={"train": "0:2", "val": "2:5"}))
    report = validate(folder, contract=CONTRACT, select=("F2",), run=RunOptions(workers=1, cache_dir=None)).report
    return report, [{"code": "F202", "key": "splits.val", "frames": None, "episode": None}]
