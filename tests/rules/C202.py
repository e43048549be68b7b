"""C202: a black second (frames 100-109 at 10 Hz) in a real camera video, found with --deep."""

import numpy as np

from camera_samples import KEY, case


def black(frames):
    return frames[:100] + [np.zeros_like(frames[0])] * 10 + frames[110:]


def run(tmp_path):
    report = case(tmp_path, black, deep=True)
    return report, [{"code": "C202", "key": KEY, "frames": [100, 109], "episode": "episode_000000"}]
