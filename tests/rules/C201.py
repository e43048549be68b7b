"""C201: frame 50 of a real camera video repeated for 2 s (frames 50-69) while the arm moves."""

from camera_samples import KEY, case


def freeze(frames):
    return frames[:50] + [frames[50]] * 20 + frames[70:]


def run(tmp_path):
    report = case(tmp_path, freeze, deep=True)
    return report, [{"code": "C201", "key": KEY, "frames": [50, 69], "episode": "episode_000000"}]
