"""F215: one data file of the real v2.1 sample re-written by pandas with its index."""

import pyarrow as pa
import pyarrow.parquet as pq

from camera_samples import DATA, format_case


def edit(folder):
    f = folder / DATA.format(3)
    table = pq.read_table(f)
    pq.write_table(table.append_column("__index_level_0__", pa.array(range(table.num_rows))), f)


def run(tmp_path):
    return format_case(tmp_path, edit), [{"code": "F215", "key": "__index_level_0__", "frames": None, "episode": None}]
