"""F203: a declared LeRobot video file is missing."""

from reader_samples import lerobot_clean

from democli.pipeline import RunOptions
from democli.pipeline.validate import validate

from conftest import CONTRACT


def run(tmp_path):
    folder = lerobot_clean(tmp_path)
    (folder / "videos" / "observation.image" / "chunk-000" / "file-000.mp4").unlink()
    report = validate(folder, contract=CONTRACT, select=("F2",), run=RunOptions(workers=1, cache_dir=None)).report
    return report, [{"code": "F203", "key": "observation.image", "frames": None, "episode": None}]
