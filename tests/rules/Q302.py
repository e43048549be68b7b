"""Q302: the same motion re-recorded a frame later with sub-millimetre noise."""

from dedup_data import build
from democli.pipeline import RunOptions
from democli.pipeline.dedup import dedup


def run(tmp_path):
    build(tmp_path / "raw", base=12, exact=0, near=1)
    report = dedup(tmp_path / "raw", run=RunOptions(workers=1, cache_dir=None)).report
    return report, [{"code": "Q302", "episode": "zz_near_0", "key": None, "frames": None}]
