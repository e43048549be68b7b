"""F210: robomimic stores no clock; validate says once that it derived one."""

from reader_samples import robomimic_file

from democli.pipeline import RunOptions
from democli.pipeline.validate import validate
from democli.synth import make_episode

from conftest import CONTRACT


def run(tmp_path):
    path = robomimic_file(tmp_path / "demos.hdf5", [make_episode(3, i)[0] for i in range(2)])
    report = validate(path, contract=CONTRACT, select=("F210",), run=RunOptions(workers=1, cache_dir=None)).report
    return report, [{"code": "F210", "key": "timestamps", "frames": None, "episode": None}]
