"""F105: a corrupt compressed image chunk, found by --deep."""

import h5py
import numpy as np

DEEP = True


def inject(folder, episode):
    with h5py.File(episode, "r") as f:
        info = f["observations/image_wrist"].id.get_chunk_info(5)
    with open(episode, "r+b") as fh:
        fh.seek(info.byte_offset + info.size // 3)
        fh.write(np.random.default_rng(0).integers(0, 256, 64, dtype=np.uint8).tobytes())
    return [{"code": "F105", "key": "observations/image_wrist", "frames": None}]
