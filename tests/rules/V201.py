"""V201: one joint never moves in any episode of the dataset (a dead encoder)."""

import h5py


def inject(folder, episode):
    for path in sorted(folder.glob("*.h5")):
        with h5py.File(path, "r+") as f:
            q = f["observations/joint_positions"]
            values = q[()]
            values[:, 6] = 0.25
            q[...] = values
    return [{"code": "V201", "key": "observations/joint_positions", "frames": None, "episode": None}]
