"""ACT / ALOHA: one HDF5 file per episode, ``/observations/{qpos, qvel, effort, images/<cam>}``,
``/action``, root attribute ``sim``.

Presented as ``observations/qpos`` (…), ``observations/image_<cam>`` and ``actions/action``;
native names are ALOHA's paths (``observations/qpos``, ``action``). The compressed variant
stores each camera as (T, L) uint8 padded JPEG bytes with ``/compress_len`` (cameras × T)
giving each frame's length; those frames are decoded (Pillow) only when the pixels are read.
ALOHA has no clock dataset: timestamps are derived from the contract's control rate, unless
the file holds ``/timestamp_measured`` (democli's ACT export), which is then the clock.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from democli.formats.canonical import _h5py
from democli.formats.episode import ArrayInfo, Episode, EpisodeRef
from democli.formats.grouped import MappedH5Episode, attrs_json
from democli.safepath import h5_open


def decode_jpeg(data: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB") if im.mode not in ("L", "RGB") else im)


CLOCK = "timestamp_measured"


class AlohaEpisode(MappedH5Episode):
    def __init__(self, ref: EpisodeRef, file_path: Path):
        h5py = _h5py()
        handle = h5_open(h5py, file_path)
        try:
            mapping, native, cams = {}, {}, []
            obs = handle["observations"]
            for key in sorted(obs.keys()):
                if isinstance(obs[key], h5py.Dataset):
                    mapping[f"observations/{key}"] = f"/observations/{key}"
                    native[f"observations/{key}"] = f"observations/{key}"
            if "images" in obs and isinstance(obs["images"], h5py.Group):
                for cam in sorted(obs["images"].keys()):
                    mapping[f"observations/image_{cam}"] = f"/observations/images/{cam}"
                    native[f"observations/images/{cam}"] = f"observations/image_{cam}"
                    cams.append(cam)
            if "action" in handle:
                mapping["actions/action"] = "/action"
                native["action"] = "actions/action"
            # democli's ACT export keeps the measured seconds beside: then that is the clock.
            clock = isinstance(handle.get(CLOCK), h5py.Dataset) and len(handle[CLOCK].shape) == 1
            if clock:
                mapping["timestamps"] = f"/{CLOCK}"
            super().__init__(
                ref, file_path, mapping, native, attrs_json(handle.attrs), derived_clock=not clock, handle=handle
            )
            self._own = True
            self._compressed: dict[str, np.ndarray] = {}
            if "compress_len" in handle:
                lengths = np.asarray(handle["compress_len"][()])
                for i, cam in enumerate(cams):
                    path = f"observations/image_{cam}"
                    info = self.arrays.get(path)
                    if info is not None and len(info.shape) == 2 and i < len(lengths):
                        self._compressed[path] = lengths[i].astype(np.int64)
                        first = self._decode(path, 0, 1)
                        self.arrays[path] = ArrayInfo(
                            (info.shape[0],) + first.shape[1:], str(first.dtype), None, "jpeg"
                        )
        except Exception:
            handle.close()
            raise

    def _decode(self, path: str, start: int, stop: int) -> np.ndarray:
        raw = self._datasets[path][start:stop]
        lengths = self._compressed[path][start:stop]
        return np.stack([decode_jpeg(bytes(row[:n])) for row, n in zip(raw, lengths)])

    def read(self, path: str) -> np.ndarray:
        if path in self._compressed:
            return self._decode(path, 0, self.arrays[path].shape[0])
        return super().read(path)

    def read_slice(self, path: str, start: int, stop: int) -> np.ndarray:
        if path in self._compressed:
            return self._decode(path, start, stop)
        return super().read_slice(path, start, stop)


def open_aloha(root: Path, ref: EpisodeRef) -> Episode:
    return AlohaEpisode(ref, root / ref.path)


def _reader():
    from democli.formats import Reader

    return Reader("aloha", open_aloha)


READER = _reader()
