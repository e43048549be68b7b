"""F208: a robomimic /data@total unlike the demos' actions."""

from reader_samples import robomimic_file

from democli.pipeline import RunOptions
from democli.pipeline.validate import validate
from democli.synth import make_episode

from conftest import CONTRACT


def run(tmp_path):
    path = robomimic_file(tmp_path / "demos.hdf5", [make_episode(3, i)[0] for i in range(2)], total=5)
    report = validate(path, contract=CONTRACT, select=("F208",), run=RunOptions(workers=1, cache_dir=None)).report
    return report, [{"code": "F208", "key": "data@total", "frames": None, "episode": None}]
