"""F214: the real v2.1 sample without its meta/episodes_stats.jsonl."""

from camera_samples import format_case


def edit(folder):
    (folder / "meta" / "episodes_stats.jsonl").unlink()


def run(tmp_path):
    return format_case(tmp_path, edit), [
        {"code": "F214", "key": "meta/episodes_stats.jsonl", "frames": None, "episode": None}
    ]
