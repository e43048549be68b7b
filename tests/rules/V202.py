"""V202: the wrist camera shows one frozen frame in every episode (found with --deep)."""

import h5py
import numpy as np

DEEP = True


def inject(folder, episode):
    for path in sorted(folder.glob("*.h5")):
        with h5py.File(path, "r+") as f:
            d = f["observations/image_wrist"]
            d[...] = np.full(d.shape, 7, dtype=d.dtype)
    return [{"code": "V202", "key": "observations/image_wrist", "frames": None, "episode": None}]
