"""T109: an episode whose stamps run regularly at 9 Hz in a 10 Hz dataset, every frame present
(wall-clock stamps over rows on the declared clock): named, and not called frame drops (T103)."""

import h5py
import numpy as np


def inject(folder, episode):
    with h5py.File(episode, "r+") as f:
        ts = f["timestamps"][()]
        f["timestamps"][...] = ts[0] + np.arange(len(ts)) / 9.0
        for key in list(f.get("observation_timestamps", {})):
            f[f"observation_timestamps/{key}"][...] = f["timestamps"][()] + 0.005
    return [{"code": "T109", "key": "timestamps", "frames": [0, len(ts) - 1]}]
