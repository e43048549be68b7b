"""The source side of every consumer check: a version folder read with democli's own reader,
turned into export vectors by the same contract, so a check compares like with like. Given the
export, it reads the source as that export did (``export.json``: every k-th frame with ``--fps``,
cameras resized with ``--image-size``), through the export's own episode view."""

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

    def __init__(self, version: Path, export: Path | None = None):
        from dataclasses import replace

        from democli.contract import load_contract
        from democli.exporters import resize
        from democli.formats import open_input

        self.input = open_input(Path(version))
        self.root = self.input.root
        self.contract = load_contract(Path(version) / "contract.yaml")
        self.layout = layout_of(self.contract)
        self.refs = {r.id: r for r in self.input.refs}
        doc = _export_doc(export)
        self.stride = int((doc.get("rate") or {}).get("every") or 1)
        if self.stride > 1:
            self.layout = replace(self.layout, hz=self.layout.hz / self.stride)
        opts = doc.get("options") or {}
        size = resize.parse_size(opts["image_size"]) if opts.get("image_size") else None
        self.placements = resize.plans(self.layout, size, opts.get("image_fit") or "pad")
        self.layout = resize.resized_layout(self.layout, size)

    def open(self, episode_id: str):
        from democli.exporters import view
        from democli.formats import open_episode

        episode = open_episode(self.input.root, self.refs[episode_id], self.contract)
        return view(episode, self.stride, self.placements)

    def frames(self, episode_id: str) -> Frames:
        with self.open(episode_id) as episode:
            return read_frames(episode, self.layout)

    def images(self, episode_id: str) -> dict[str, np.ndarray]:
        with self.open(episode_id) as episode:
            return {cam: np.asarray(episode.read(path)) for path, cam in self.layout.images}

    def metadata(self, episode_id: str) -> dict:
        return self.frames(episode_id).metadata


def _export_doc(export: Path | None) -> dict:
    """The export's export.json (at its top, or one level up for a split's folder); {} without one."""
    import json

    if export is None:
        return {}
    for folder in (Path(export), Path(export).parent):
        if (folder / "export.json").is_file():
            return json.loads((folder / "export.json").read_text(encoding="utf-8"))
    return {}
