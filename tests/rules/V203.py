"""V203: the recorder wrote delta_ee's x channel into its roll slot too, in every episode."""

import h5py


def inject(folder, episode):
    for path in sorted(folder.glob("*.h5")):
        with h5py.File(path, "r+") as f:
            d = f["actions/delta_ee"]
            values = d[()]
            values[:, 3] = values[:, 0]
            d[...] = values
    return [{"code": "V203", "key": "actions/delta_ee", "frames": None, "episode": None}]
