"""C301: over frames 50-80 the wrist camera captured 12 ms after its tick and the external one
12 ms before it: each within T105's 15 ms of its own tick, 24 ms apart from each other."""

import h5py


def inject(folder, episode):
    with h5py.File(episode, "r+") as f:
        ts = f["timestamps"][()]
        assert len(ts) > 80, len(ts)
        for key, offset in (("image_wrist", 0.012), ("image_external", -0.012)):
            d = f[f"observation_timestamps/{key}"]
            cap = d[()]
            cap[50:81] = ts[50:81] + offset
            d[...] = cap
    return [{"code": "C301", "key": "observations/image_external", "frames": [50, 80]}]
