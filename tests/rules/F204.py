"""F204: a feature declared 20-D over 19-D data."""

from reader_samples import edit_info, lerobot_clean

from democli.pipeline import RunOptions
from democli.pipeline.validate import validate

from conftest import CONTRACT


def run(tmp_path):
    folder = lerobot_clean(tmp_path)
    edit_info(folder, lambda info: info["features"]["observation.state"].update(shape=[20]))
    report = validate(folder, contract=CONTRACT, select=("F2",), run=RunOptions(workers=1, cache_dir=None)).report
    return report, [{"code": "F204", "key": "observation.state", "frames": None, "episode": None}]
