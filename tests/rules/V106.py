"""V106: a generator bug froze delta_ee at one vector for the whole episode."""

import h5py


def inject(folder, episode):
    with h5py.File(episode, "r+") as f:
        d = f["actions/delta_ee"]
        values = d[()]
        values[:] = values[len(values) // 2]
        d[...] = values
        frames = len(values)
    return [{"code": "V106", "key": "actions/delta_ee", "frames": [0, frames - 1]}]
