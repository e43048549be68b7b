"""A PyTorch Dataset over a canonical version folder: observation history windows and action
chunks with padding masks, normalised with the version's train ``stats.json``.

    from democli.loader import EpisodeDataset
    ds = EpisodeDataset("build/06-normalize", split="train", chunk=16, history=2)
    item = ds[0]   # observation.state (history, S), action (chunk, A), <camera> (history, C, H, W),
                   # observation_pad (history,), action_pad (chunk,) — True where a step was padded

One item per frame ``t``: observations ``t - history + 1 … t`` (before the start: the first
frame repeated, marked padded) and actions ``t … t + chunk - 1`` (after the end: the last action
repeated, marked padded) — the windows ACT and Diffusion Policy train on. Vectors follow the
contract's ``export:`` block. Each key is normalised by its own policy (mean_std, min_max,
quantile with q01/q99, none); images are scaled to [0, 1] and passed to ``image_transform``.
torch is imported here only: democli itself never needs it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import numpy as np

try:
    import torch
    from torch.utils.data import Dataset
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError(f"democli.loader needs PyTorch ({exc}); install it with pip install torch") from None

from democli.errors import InputError, UsageError
from democli.version import has_sidecar, read_sidecar


def _normaliser(stats: dict[str, Any] | None, dims: int) -> Callable[[np.ndarray], np.ndarray]:
    if not stats:
        return lambda x: x
    policy = stats.get("policy", "mean_std")
    if policy == "none":
        return lambda x: x
    if policy == "mean_std":
        mean, std = np.asarray(stats["mean"], np.float32), np.asarray(stats["std"], np.float32)
        std = np.where(std > 0, std, 1.0).astype(np.float32)  # a constant dimension stays put
        return lambda x: (x - mean) / std
    lo_key, hi_key = ("min", "max") if policy == "min_max" else ("q01", "q99")
    lo, hi = np.asarray(stats[lo_key], np.float32), np.asarray(stats[hi_key], np.float32)
    span = np.where(hi > lo, hi - lo, 1.0).astype(np.float32)
    return lambda x: 2.0 * (x - lo) / span - 1.0


class EpisodeDataset(Dataset):
    def __init__(
        self,
        version_dir,
        split: str | None = "train",
        chunk: int = 16,
        history: int = 2,
        normalize: bool = True,
        image_transform: Callable | None = None,
    ):
        from democli.contract import load_contract
        from democli.exporters.vectors import layout_of
        from democli.formats import open_input

        if chunk < 1 or history < 1:
            raise UsageError("chunk and history must be at least 1")
        self.root = Path(version_dir)
        self.input = open_input(self.root)
        if self.input.manifest is None:
            raise UsageError(f"{self.root} is not a version folder (no dataset.json)")
        self.contract = load_contract(self.root / "contract.yaml")
        self.layout = layout_of(self.contract)
        self.chunk, self.history, self.image_transform = chunk, history, image_transform
        refs = list(self.input.refs)
        if split is not None:
            if not has_sidecar(self.root, "splits.json"):
                raise UsageError(f"{self.root} has no splits.json; pass split=None for every episode")
            assigned = json.loads(read_sidecar(self.root, "splits.json"))["episodes"]
            refs = [r for r in refs if assigned.get(r.id) == split]
            if not refs:
                raise InputError(f"{self.root}: no episode in split {split!r}")
        self.refs = refs
        stats = {}
        if normalize:
            if not has_sidecar(self.root, "stats.json"):
                raise UsageError(f"{self.root} has no stats.json; run democli normalize, or pass normalize=False")
            stats = json.loads(read_sidecar(self.root, "stats.json"))["features"]
        self._norm = {
            p.path: _normaliser(stats.get(p.path), p.stop - p.start) for p in (*self.layout.state, *self.layout.action)
        }
        self.lengths = []
        for ref in refs:
            with self._open(ref) as ep:
                self.lengths.append(ep.arrays["timestamps"].frames)
        self.starts = np.concatenate([[0], np.cumsum(self.lengths)]).astype(np.int64)
        self._cached: tuple[int, dict] | None = None

    def _open(self, ref):
        from democli.formats import open_episode

        return open_episode(self.input.root, ref, self.contract)

    def __len__(self) -> int:
        return int(self.starts[-1])

    def _vectors(self, e: int) -> dict:
        if self._cached is not None and self._cached[0] == e:
            return self._cached[1]
        with self._open(self.refs[e]) as ep:
            out = {}
            for name, parts in (("state", self.layout.state), ("action", self.layout.action)):
                cols = [
                    self._norm[p.path](np.asarray(ep.read(p.path), np.float32).reshape(self.lengths[e], -1))
                    for p in parts
                ]
                out[name] = np.concatenate(cols, axis=1).astype(np.float32)
            meta = json.loads(ep.metadata_raw) if ep.metadata_raw else {}
        from democli.exporters.vectors import task_text

        out["task"] = task_text(meta if isinstance(meta, dict) else {}, self.layout)
        self._cached = (e, out)
        return out

    def __getitem__(self, index: int) -> dict[str, Any]:
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(index)
        e = int(np.searchsorted(self.starts, index, side="right") - 1)
        t = index - int(self.starts[e])
        n = self.lengths[e]
        obs_idx = np.arange(t - self.history + 1, t + 1)
        act_idx = np.arange(t, t + self.chunk)
        obs_pad, act_pad = obs_idx < 0, act_idx >= n
        obs_idx, act_idx = np.clip(obs_idx, 0, n - 1), np.clip(act_idx, 0, n - 1)
        v = self._vectors(e)
        item: dict[str, Any] = {
            "observation.state": torch.from_numpy(v["state"][obs_idx]),
            "action": torch.from_numpy(v["action"][act_idx]),
            "observation_pad": torch.from_numpy(obs_pad),
            "action_pad": torch.from_numpy(act_pad),
            "task": v["task"],
            "episode": self.refs[e].id,
            "frame_index": t,
        }
        if self.layout.images:
            lo, hi = int(obs_idx.min()), int(obs_idx.max()) + 1
            with self._open(self.refs[e]) as ep:
                for path, cam in self.layout.images:
                    frames = np.asarray(ep.read_slice(path, lo, hi))[obs_idx - lo]
                    img = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0
                    item[f"observation.images.{cam}"] = self.image_transform(img) if self.image_transform else img
        return item
