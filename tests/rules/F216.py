"""F216: LeRobot info.json fps of 0 (the real v3.0 sample, repaired, then damaged)."""

from reader_samples import edit_info, lerobot_clean

from democli.pipeline import RunOptions
from democli.pipeline.validate import validate

from conftest import CONTRACT


def run(tmp_path):
    folder = lerobot_clean(tmp_path)
    edit_info(folder, lambda info: info.update(fps=0))
    report = validate(folder, contract=CONTRACT, select=("F2",), run=RunOptions(workers=1, cache_dir=None)).report
    return report, [{"code": "F216", "key": "meta/info.json", "frames": None, "episode": None}]
