"""C102: a real camera video re-encoded with its frames from 100 on presented 40 ms late: those
rows have no frame within lerobot's 1e-4 s tolerance; the rows before stay quiet."""

from camera_samples import KEY, case, rows


def run(tmp_path):
    report = case(tmp_path, shift_s=0.040, shift_from=100)
    return report, [{"code": "C102", "key": KEY, "frames": [100, rows(0) - 1], "episode": "episode_000000"}]
