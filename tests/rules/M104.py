"""M104: the metadata's success written as the string "False": read as unknown, never a failure."""

import json

import h5py


def inject(folder, episode):
    with h5py.File(episode, "r+") as f:
        md = json.loads(f.attrs["metadata"])
        md["success"] = "False"
        f.attrs["metadata"] = json.dumps(md)
    return [{"code": "M104", "key": "metadata/success", "frames": None}]
