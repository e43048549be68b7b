"""C103: a real camera video cut short by 30 frames: the episode's last 30 rows lie past its end."""

from camera_samples import KEY, case, rows


def run(tmp_path):
    n = rows(0)
    report = case(tmp_path, lambda frames: frames[:-30])
    return report, [{"code": "C103", "key": KEY, "frames": [n - 30, n - 1], "episode": "episode_000000"}]
