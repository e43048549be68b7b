"""F213: the real v2.1 sample's task_index column dropped from its data and its info.json
(a column info.json still declared would be F204's)."""

import pyarrow.parquet as pq

from camera_samples import format_case
from reader_samples import edit_info


def edit(folder):
    for f in sorted((folder / "data").rglob("*.parquet")):
        pq.write_table(pq.read_table(f).drop_columns(["task_index"]), f)
    edit_info(folder, lambda info: info["features"].pop("task_index"))


def run(tmp_path):
    return format_case(tmp_path, edit), [{"code": "F213", "key": "task_index", "frames": None, "episode": None}]
