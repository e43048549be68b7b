"""F109: joint_positions stored as one gzip chunk declared (10^7, 7) float32 (267 MiB): a few
hundred KB on disk, but reading any frame would decompress the whole chunk."""

import zlib

import h5py
import numpy as np

CHUNK = (10**7, 7)


def inject(folder, episode):
    with h5py.File(episode, "r+") as f:
        frames = f["observations/joint_positions"].shape[0]
        del f["observations/joint_positions"]
        # A chunk larger than the dataset is allowed only along an extendible dimension.
        dset = f["observations"].create_dataset(
            "joint_positions", shape=(frames, 7), maxshape=(None, 7), chunks=CHUNK, dtype="f4", compression="gzip"
        )
        packer = zlib.compressobj(1)
        row_block = bytes(CHUNK[1] * 4 * 10**5)
        data = b"".join(packer.compress(row_block) for _ in range(CHUNK[0] // 10**5)) + packer.flush()
        dset.id.write_direct_chunk((0, 0), data)
    assert np.prod(CHUNK) * 4 > 256 << 20
    return [{"code": "F109", "key": "observations/joint_positions", "frames": None}]
