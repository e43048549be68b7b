"""F209: a robomimic mask naming a demo the file does not hold."""

from reader_samples import robomimic_file

from democli.pipeline import RunOptions
from democli.pipeline.validate import validate
from democli.synth import make_episode

from conftest import CONTRACT


def run(tmp_path):
    path = robomimic_file(
        tmp_path / "demos.hdf5", [make_episode(3, i)[0] for i in range(2)], masks={"train": ["demo_0", "demo_7"]}
    )
    report = validate(path, contract=CONTRACT, select=("F209",), run=RunOptions(workers=1, cache_dir=None)).report
    return report, [{"code": "F209", "key": "mask/train", "frames": None, "episode": None}]
