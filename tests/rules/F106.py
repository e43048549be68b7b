"""F106: a dataset that declares 10^9 frames exhausts the worker's memory limit; the run goes on."""

import h5py

MAX_MEMORY_MB = 1024


def inject(folder, episode):
    with h5py.File(episode, "r+") as f:
        del f["timestamps"]
        f.create_dataset("timestamps", shape=(10**9,), dtype="f8", chunks=(2**20,), fillvalue=0.0)
    return [{"code": "F106", "key": None, "frames": None}]
