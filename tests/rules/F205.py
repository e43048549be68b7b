"""F205: meta/stats.json left from another version of the data (its frame count is stale)."""

import json

from reader_samples import lerobot_clean

from democli.pipeline import RunOptions
from democli.pipeline.validate import validate

from conftest import CONTRACT


def run(tmp_path):
    folder = lerobot_clean(tmp_path)
    path = folder / "meta" / "stats.json"
    stats = json.loads(path.read_text())
    stats["action"]["count"] = [14983]
    path.write_text(json.dumps(stats))
    report = validate(folder, contract=CONTRACT, select=("F2",), run=RunOptions(workers=1, cache_dir=None)).report
    return report, [{"code": "F205", "key": "action", "frames": None, "episode": None}]
