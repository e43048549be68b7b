"""The source side of every consumer check: a version folder read with democli's own reader,
turned into export vectors by the same contract, so a check compares like with like."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from democli.exporters.vectors import Frames, layout_of, read_frames


class SourceEpisodes:
    # Mean absolute error per pixel (0..255) a lossy frame may have: yuv420p at CRF 30 on the
    # synthetic 96x96 scenes measures at worst 5.7 (AV1) and 7.2 (h264) per frame (3.6 and 5.6 on
    # average); 10 leaves room, and the alignment check (a decoded frame is nearest its own
    # source frame) catches an off-by-one frame, which a tolerance alone would not.
    video_tolerance = 10.0

    def __init__(self, version: Path):
        from democli.contract import load_contract
        from democli.formats import open_input

        self.input = open_input(Path(version))
        self.root = self.input.root
        self.contract = load_contract(Path(version) / "contract.yaml")
        self.layout = layout_of(self.contract)
        self.refs = {r.id: r for r in self.input.refs}

    def open(self, episode_id: str):
        from democli.formats import open_episode

        return open_episode(self.input.root, self.refs[episode_id], self.contract)

    def frames(self, episode_id: str) -> Frames:
        with self.open(episode_id) as episode:
            return read_frames(episode, self.layout)

    def images(self, episode_id: str) -> dict[str, np.ndarray]:
        with self.open(episode_id) as episode:
            return {cam: np.asarray(episode.read(path)) for path, cam in self.layout.images}

    def metadata(self, episode_id: str) -> dict:
        return self.frames(episode_id).metadata
