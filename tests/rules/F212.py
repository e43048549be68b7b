"""F212: the real v2.1 sample's data_path rewritten with v3.0's {chunk_index} placeholder."""

from camera_samples import format_case
from reader_samples import edit_info


def edit(folder):
    edit_info(
        folder, lambda info: info.update(data_path="data/chunk-{chunk_index:03d}/episode_{episode_index:06d}.parquet")
    )


def run(tmp_path):
    return format_case(tmp_path, edit), [
        {"code": "F212", "key": "meta/info.json:data_path", "frames": None, "episode": None}
    ]
