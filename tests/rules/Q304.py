"""Q304: a new batch repeats an episode of the existing dataset given with --against."""

import shutil

from dedup_data import build
from democli.pipeline import RunOptions
from democli.pipeline.dedup import dedup


def run(tmp_path):
    build(tmp_path / "raw", base=4, exact=1, near=0)
    (tmp_path / "new").mkdir()
    shutil.move(tmp_path / "raw" / "zz_exact_0.h5", tmp_path / "new" / "zz_exact_0.h5")
    report = dedup(tmp_path / "new", against=tmp_path / "raw", run=RunOptions(workers=1, cache_dir=None)).report
    return report, [{"code": "Q304", "episode": "zz_exact_0", "key": None, "frames": None}]
