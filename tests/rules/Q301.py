"""Q301: an exact copy of an episode's actions in the same dataset."""

from dedup_data import build
from democli.pipeline import RunOptions
from democli.pipeline.dedup import dedup


def run(tmp_path):
    build(tmp_path / "raw", base=4, exact=1, near=0)
    report = dedup(tmp_path / "raw", run=RunOptions(workers=1, cache_dir=None)).report
    return report, [{"code": "Q301", "episode": "zz_exact_0", "key": None, "frames": None}]
