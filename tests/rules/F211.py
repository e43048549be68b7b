"""F211: a LeRobot video shorter than the episodes it is declared to hold (a cut re-encode)."""

from reader_samples import lerobot_clean, write_video

from democli.pipeline import RunOptions
from democli.pipeline.validate import validate

from conftest import CONTRACT


def run(tmp_path):
    folder = lerobot_clean(tmp_path)
    write_video(folder / "videos" / "observation.image" / "chunk-000" / "file-000.mp4", frames=600, fps=30)
    report = validate(folder, contract=CONTRACT, select=("F2",), run=RunOptions(workers=1, cache_dir=None)).report
    return report, [{"code": "F211", "key": "observation.image", "frames": None, "episode": None}]
