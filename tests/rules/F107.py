"""F107: a dataset written with a filter that is not built in (blosc, id 32001)."""

import h5py
import numpy as np


def inject(folder, episode):
    with h5py.File(episode, "r+") as f:
        data = f["observations/joint_positions"][()]
        del f["observations/joint_positions"]
        space = h5py.h5s.create_simple(data.shape)
        dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
        dcpl.set_chunk((16, data.shape[1]))
        # Optional, so HDF5 writes the data unfiltered when the filter is absent, but the
        # pipeline still names it: readers without the plugin must be told.
        dcpl.set_filter(32001, h5py.h5z.FLAG_OPTIONAL, (2, 2, 4, 0, 5, 1, 1))
        dsid = h5py.h5d.create(
            f["observations"].id, b"joint_positions", h5py.h5t.py_create(np.float32), space, dcpl=dcpl
        )
        dsid.write(h5py.h5s.ALL, h5py.h5s.ALL, np.ascontiguousarray(data))
    return [{"code": "F107", "key": "observations/joint_positions", "frames": None}]
