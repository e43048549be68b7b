"""T110: the stamps jump half a period late from frame 40 on: the 40 frames before the jump are
off the control grid the later, longer run sets (no gap: the step is 1.5 periods)."""

import h5py


def inject(folder, episode):
    with h5py.File(episode, "r+") as f:
        ts = f["timestamps"][()]
        ts[40:] += 0.05
        f["timestamps"][...] = ts
        for key in list(f.get("observation_timestamps", {})):
            cap = f[f"observation_timestamps/{key}"][()]
            cap[40:] += 0.05
            f[f"observation_timestamps/{key}"][...] = cap
    return [{"code": "T110", "key": "timestamps", "frames": [0, 39]}]
