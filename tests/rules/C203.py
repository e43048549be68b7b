"""C203: a blown-out second (frames 100-109) in a real camera video: the picture still shows
(a spread of luminance) but every pixel sits near white."""

from camera_samples import KEY, case


def blown(frames):
    return frames[:100] + [f // 32 + 247 for f in frames[100:110]] + frames[110:]


def run(tmp_path):
    report = case(tmp_path, blown, deep=True)
    return report, [{"code": "C203", "key": KEY, "frames": [100, 109], "episode": "episode_000000"}]
